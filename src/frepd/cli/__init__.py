"""The ``frepd`` command line: a thin layer over the library API, one module per group of
commands (each registers itself on :data:`frepd.cli.app.app`)."""

from frepd.cli import bench, demo, objects  # noqa: F401  (register the commands)
from frepd.cli.app import app

__all__ = ["app"]
