"""Warp kernels (installed as ``smdjax.kernels``); imported only by the Newton backend."""
