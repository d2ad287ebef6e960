"""The ``frepd`` command line: a thin layer over the library API. Every module of this package
is one command or one group of commands and registers itself on the Typer apps of
:mod:`frepd.cli.app` when imported; importing the package imports them all."""

import importlib
import pkgutil

from frepd.cli.app import app, unwrap_help

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")
unwrap_help(app)

__all__ = ["app"]
