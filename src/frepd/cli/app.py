"""Shared pieces of the ``frepd`` command line: the Typer apps, consoles, device choice and
the one way a command fails (one red sentence, exit code 2)."""

from __future__ import annotations

import typer
from rich.console import Console

from frepd.errors import FrepdInputError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Projective Dynamics of free-form objects.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: print numbers and write JSON.")
app.add_typer(bench_app, name="bench")
console = Console(width=None if Console().is_terminal else 140)
err_console = Console(stderr=True)


def resolve_device(device: str) -> str:
    """'auto' → 'cuda' when a CUDA device is present, else 'cpu'; other names are checked."""
    import warp as wp

    wp.config.quiet = True  # no start-up banner
    wp.config.log_level = wp.LOG_WARNING  # no per-module compile/load lines
    wp.init()
    if device == "auto":
        return "cuda" if wp.is_cuda_available() else "cpu"
    try:
        wp.get_device(device)
    except Exception:
        raise FrepdInputError(f"device '{device}' is not available here; use cpu, cuda or auto") from None
    return device


def fail(message: str) -> None:
    err_console.print(f"[bold red]error:[/] {message}", soft_wrap=True, highlight=False)
    raise typer.Exit(code=2)


def guard(action):
    """Run ``action``; a FrepdInputError becomes one red line and exit code 2."""
    try:
        return action()
    except FrepdInputError as exc:
        fail(str(exc))
