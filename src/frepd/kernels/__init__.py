"""Warp kernel sources. Load them through :func:`frepd.precision.kernel_module`; they import
nothing from frepd but the precision loader and each other."""
