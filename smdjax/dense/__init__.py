"""Placeholder package created by the layout; filled by its issue."""
