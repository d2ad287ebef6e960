"""Shared pieces of the ``frepd`` command line: the Typer apps, consoles, a quiet Warp, device
choice and the one way a command fails (one red sentence, exit code 2)."""

from __future__ import annotations

import os
import sys
import tempfile

import typer
from rich.console import Console
from rich.markup import escape

from frepd.errors import FrepdInputError
from frepd.precision import check_device

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Projective Dynamics of free-form objects.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: print numbers and write JSON.")
app.add_typer(bench_app, name="bench")
console = Console(width=None if Console().is_terminal else 140)
err_console = Console(stderr=True)

_warp_notes: list[str] | None = None  # what Warp's native code printed while it started


def init_warp() -> list[str]:
    """Start Warp without its banner, its module-load lines and its native start-up warnings
    (such as "CUDA driver not found") reaching the terminal. Returns those warnings, one per
    line (``frepd info`` shows why CUDA is not usable from them)."""
    global _warp_notes
    import warp as wp

    wp.config.quiet = True  # no start-up banner
    wp.config.log_level = wp.LOG_WARNING  # no per-module compile/load lines
    if _warp_notes is None:
        with tempfile.TemporaryFile() as captured:
            sys.stderr.flush()
            saved = os.dup(2)
            os.dup2(captured.fileno(), 2)  # the native library writes to file descriptor 2
            try:
                wp.init()
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            captured.seek(0)
            text = captured.read().decode(errors="replace")
        _warp_notes = [line.strip() for line in text.splitlines() if line.strip()]
    return _warp_notes


@app.callback()
def _quiet_libraries() -> None:
    """Projective Dynamics of free-form objects."""
    init_warp()


def resolve_device(device: str) -> str:
    """'auto' → 'cuda' when a CUDA device is present, else 'cpu'; other names are checked."""
    import warp as wp

    init_warp()
    if device == "auto":
        return "cuda" if wp.is_cuda_available() else "cpu"
    return check_device(device)


def fail(message: str) -> None:
    """Print ``message`` as one red error line (as plain text: brackets such as ``frepd[cluster]``
    are not Rich markup) and exit with code 2."""
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True, highlight=False)
    raise typer.Exit(code=2)


def guard(action):
    """Run ``action``; a FrepdInputError becomes one red line and exit code 2."""
    try:
        return action()
    except FrepdInputError as exc:
        fail(str(exc))
