"""Scene data and procedural asset generators (installed as ``smdjax.scenes``)."""

from importlib import resources


def data_path(*parts: str):
    """Path of a data file shipped in this package (never relative to the working directory)."""
    return resources.files(__name__).joinpath(*parts)
