"""Shared pieces of the ``frepd`` command line: the Typer apps, consoles, a quiet Warp, device
choice and the one way a command fails (one red sentence, exit code 2)."""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from typer.core import TyperOption

from frepd.errors import FrepdInputError
from frepd.precision import init_warp, resolve_device

__all__ = ["JSON_HELP", "app", "bench_app", "bench_table", "check_json_output", "console", "err_console", "fail",
           "guard", "init_warp", "resolve_device", "write_json_output", "wrote"]

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Projective Dynamics of free-form objects.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: print numbers (and write JSON with --json).")
app.add_typer(bench_app, name="bench")
console = Console(width=None if Console().is_terminal else 140)
err_console = Console(stderr=True)
JSON_HELP = "Also write the results to this .json file."

def _flag_type(option: TyperOption, ctx) -> str | None:
    """The type shown in --help: none for flags (they take no value; Typer would show <bool>)."""
    return None if option.is_flag else _option_type(option, ctx)


_option_type = TyperOption.display_type_rich
TyperOption.display_type_rich = _flag_type


def unwrap(text: str) -> str:
    """Help text with the line breaks of its source removed (one line per paragraph), so that
    --help wraps it to the terminal; a paragraph that starts with a backspace keeps its lines."""
    paragraphs = inspect.cleandoc(text).split("\n\n")
    return "\n\n".join(p if p.startswith("\b") else " ".join(p.split()) for p in paragraphs)


def unwrap_help(typer_app: typer.Typer) -> None:
    """Unwrap the help of every command and group of ``typer_app`` (docstrings included)."""
    for command in typer_app.registered_commands:
        command.help = unwrap(command.help or inspect.getdoc(command.callback) or "")
    for group in typer_app.registered_groups:
        info = group.typer_instance.info
        if isinstance(info.help, str):
            info.help = unwrap(info.help)
        unwrap_help(group.typer_instance)


@app.callback()
def _quiet_libraries() -> None:
    """Projective Dynamics of free-form objects."""
    init_warp()


def bench_table(title: str, headers: tuple[str, ...], units: tuple[str, ...] | None = None,
                names: tuple[str, ...] = ()) -> Table:
    """A table under ``title`` (a sentence), with a dim row of ``units`` first: numbers to the
    right, the columns ``names`` (text) to the left; lines under the headers only, so that a
    dozen columns fit 100 characters."""
    out = Table(title=title, box=box.SIMPLE_HEAD, collapse_padding=True, pad_edge=False,
                show_edge=False)
    for header in headers:
        out.add_column(header, justify="left" if header in names else "right")
    if units is not None:
        out.add_row(*units, style="dim", end_section=True)
    return out


def check_json_output(path: Path | None) -> None:
    """Refuse an unwritable --json path before a benchmark runs (None: no JSON asked for)."""
    from frepd.io.atomic import check_output_path

    if path is not None:
        check_output_path(path, (".json",), option="--json")


def write_json_output(path: Path | None, result: dict) -> None:
    """Write a benchmark's results to the --json path, if one was given."""
    from frepd.io.atomic import write_json_atomic

    if path is not None:
        write_json_atomic(path, result)


def wrote(*paths: Path | None) -> None:
    """Say which of ``paths`` (None: not asked for) were written, if any."""
    written = [str(p) for p in paths if p is not None]
    if written:
        console.print(f"wrote {' and '.join(written)}", highlight=False, markup=False)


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
