"""Write docs/cli.md: the plain-text help of every frepd command, so the CLI reference never
drifts from the code. Run: .venv/bin/python tools/cli_doc.py"""

from pathlib import Path

import click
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


def plain_help(command: click.Command, path: list[str]) -> str:
    """The help of ``command`` as click formats it (no Rich boxes)."""
    context = click.Context(command, info_name=" ".join(path), terminal_width=100, max_content_width=100)
    formatter = context.make_formatter()
    click.Command.format_usage(command, context, formatter)
    if command.help:
        formatter.write_paragraph()
        formatter.write_text(click.unstyle(command.help).replace("\b\n", ""))
    click.Command.format_options(command, context, formatter)
    return formatter.getvalue().rstrip()


def sections(group: click.Group, path: list[str]) -> list[str]:
    out = []
    for name in group.list_commands(click.Context(group)):
        command = group.get_command(click.Context(group), name)
        if hasattr(command, "list_commands"):  # a group (Typer vendors its own click classes)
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
