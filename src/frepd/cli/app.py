"""Shared pieces of the ``frepd`` command line: the Typer apps, consoles, a quiet Warp, device
choice and the one way a command fails (one red sentence, exit code 2)."""

from __future__ import annotations

import warnings

import typer
from rich.console import Console
from rich.markup import escape

from frepd.errors import FrepdInputError
from frepd.precision import init_warp, resolve_device

__all__ = ["app", "bench_app", "console", "err_console", "fail", "guard", "init_warp", "resolve_device"]

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Projective Dynamics of free-form objects.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: print numbers and write JSON.")
app.add_typer(bench_app, name="bench")
console = Console(width=None if Console().is_terminal else 140)
err_console = Console(stderr=True)

@app.callback()
def _quiet_libraries() -> None:
    """Projective Dynamics of free-form objects."""
    init_warp()


def fail(message: str) -> None:
    """Print ``message`` as one red error line (as plain text: brackets such as ``frepd[cluster]``
    are not Rich markup) and exit with code 2."""
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True, highlight=False)
    raise typer.Exit(code=2)


def guard(action):
    """Run ``action`` and return what it returns: a FrepdInputError becomes one red line and
    exit code 2, and library warnings (re-wound tetrahedra ...) yellow lines instead of Python's
    ``file:line: UserWarning`` output."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        try:
            return action()
        except FrepdInputError as exc:
            fail(str(exc))
        finally:
            for warning in caught:
                err_console.print(f"[yellow]warning:[/] {escape(str(warning.message))}", soft_wrap=True,
                                  highlight=False)
