"""Write docs/cli.md: the plain-text help of every frepd command, so the CLI reference never
drifts from the code. Run: .venv/bin/python tools/cli_doc.py"""

import re
from pathlib import Path

import typer.main

from frepd.cli import app

INTRO = """# Command line

Every command is a thin layer over the library API. Bad input ends with one red line that names
the file, key, field or element and what to do (exit code 2), never a traceback, and leaves no
partial output: outputs are checked before any work starts and written atomically. `--device
auto` picks CUDA when a GPU is usable, else the CPU. Scene files: [scenes.md](scenes.md); sweeps:
[sweeps.md](sweeps.md); the viewer: [viewer.md](viewer.md); benchmarks and their latest numbers:
[benchmarks.md](benchmarks.md); what bad input and extreme parameters do: [reliability.md](reliability.md).

This page is generated from the commands' own help by `python tools/cli_doc.py`.
"""


ANSI_STYLE = re.compile(r"\x1b\[[0-9;]*m")


def plain_help(command, path: list[str]) -> str:
    """The help of ``command`` in click's plain format: its usage, help text and options (not
    Typer's ``format_help``, which draws Rich boxes)."""
    context = command.context_class(command, info_name=" ".join(path), terminal_width=100, max_content_width=100)
    formatter = context.make_formatter()
    command.format_usage(context, formatter)
    if command.help:
        formatter.write_paragraph()
        formatter.write_text(ANSI_STYLE.sub("", command.help).replace("\b\n", ""))
    command.format_options(context, formatter)
    return formatter.getvalue().rstrip()


def sections(group, path: list[str]) -> list[str]:
    out = []
    context = group.context_class(group)
    for name in group.list_commands(context):
        command = group.get_command(context, name)
        if hasattr(command, "list_commands"):  # a group
            out += sections(command, [*path, name])
        else:
            full = [*path, name]
            out.append(f"## `{' '.join(full)}`\n\n```\n{plain_help(command, full)}\n```\n")
    return out


CLI_MD = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def reference() -> str:
    """The text of docs/cli.md for the commands as they are now."""
    return INTRO + "\n" + "\n".join(sections(typer.main.get_command(app), ["frepd"]))


def main() -> None:
    CLI_MD.write_text(reference(), encoding="utf-8")


if __name__ == "__main__":
    main()
