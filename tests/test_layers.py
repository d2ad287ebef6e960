"""The README's layer table ("## Layout": path | holds | may import) holds for the code: every
import (and every kernel_module load) of a file under src/frepd names only what its row allows.

A file belongs to the row with the longest path that contains it; so does an imported module. A
row may import itself and the rows inside its own folder, the rows its "may import" cell names
(a parenthesis narrows a name to one module, or "`.frep` only" to the files named so), "below":
every earlier row, and the rows marked "every layer may import them"."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "src" / "frepd"
EVERY_LAYER = "every layer may import them"


def layout_rows() -> list[tuple[list[str], str]]:
    """(the row's paths relative to src/frepd without suffix, its "may import" cell), in order."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    rows, folder = [], ""
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        keys = []
        for path in re.findall(r"`([^`]+)`", cells[0]):
            path = path.removeprefix("src/frepd/")
            if "/" not in path.rstrip("/") and path.endswith(".py") and keys:
                path = folder + path  # "`src/frepd/topology.py`, `reorder.py`": the same folder
            folder = path[: path.rstrip("/").rfind("/") + 1]
            keys.append(path.rstrip("/").removesuffix(".py"))
        rows.append((keys, cells[2]))
    return rows


ROWS = layout_rows()
KEYS = [k for keys, _ in ROWS for k in keys]


def row_of(path: str) -> str | None:
    """The row key (longest path) holding the module path ``path`` ("solvers/pd/kernels/combine")."""
    matches = [k for k in KEYS if path == k or path.startswith(k + "/")]
    return max(matches, key=len) if matches else None


def rules() -> dict[str, list[tuple[str, str | None]]]:
    """Per row key: the (row key, qualifier) pairs it may import."""
    everyone = [(k, None) for keys, rule in ROWS if EVERY_LAYER in rule for k in keys]
    allowed = {}
    for i, (keys, rule) in enumerate(ROWS):
        below = [(k, None) for earlier, _ in ROWS[:i] for k in earlier]
        targets = [(k, None) for k in keys] + everyone
        cell = re.sub(r"\s*\(" + EVERY_LAYER + r"[^)]*\)", "", rule).strip()
        if cell == "everything":
            targets += [(k, None) for k in KEYS]
        elif cell.startswith("everything below"):
            targets += below
        elif cell != "—":
            for part in [p.strip() for p in re.split(r",|\band\b", cell) if p.strip()]:
                if part == "each other":
                    continue  # the row itself
                if part == "below":
                    targets += below
                    continue
                m = re.fullmatch(r"([\w/]+)(?: \((.+)\))?", part)
                assert m, f"unreadable layout rule {part!r}"
                assert m.group(1) in KEYS, f"layout rule names no row: {part!r}"
                targets.append((m.group(1), m.group(2)))
        for k in keys:
            allowed[k] = targets + [(inner, None) for inner in KEYS if inner.startswith(k + "/")]
    return allowed


RULES = rules()


def frepd_imports(path: Path) -> set[str]:
    """Module paths ("physics/model/Model") ``path`` imports at any depth or loads with kernel_module."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names]
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and getattr(node.func, "id", getattr(node.func, "attr", None)) == "kernel_module"):
            value = node.args[0].value
            names = [f"frepd.{value}" if "." in value else f"frepd.kernels.{value}"]
        found |= {n.removeprefix("frepd").lstrip(".").replace(".", "/") for n in names if n.split(".")[0] == "frepd"}
    return found


def permitted(source: Path, target: str) -> bool:
    """Whether the file ``source`` may import the module path ``target`` ("" is the package root:
    its ``__version__``)."""
    if target in ("", "__version__"):
        return True
    layer, goal = row_of(source.relative_to(SOURCE).with_suffix("").as_posix()), row_of(target)
    for key, qualifier in RULES[layer]:
        if key != goal:
            continue
        if qualifier is None:
            return True
        only = re.fullmatch(r"`\.(\w+)` only", qualifier)
        if only and only.group(1) in source.name:
            return True
        if not only and target.removeprefix(key + "/").split("/")[0] == qualifier:
            return True
    return False


def test_every_file_has_a_row():
    files = [p.relative_to(SOURCE).with_suffix("").as_posix() for p in SOURCE.rglob("*.py")]
    assert not [f for f in files if f != "__init__" and row_of(f) is None]


def test_every_layer_imports_only_what_the_readme_allows():
    broken = sorted(f"{p.relative_to(SOURCE)} imports {t.replace('/', '.')}" for p in SOURCE.rglob("*.py")
                    if p != SOURCE / "__init__.py" for t in frepd_imports(p) if not permitted(p, t))
    assert not broken, "\n".join(broken)


@pytest.mark.parametrize("source, target, allowed", [
    ("kernels/constraints.py", "physics/model", False),
    ("kernels/constraints.py", "kernels/polar", True),
    ("kernels/constraints.py", "solvers/pd/kernels/combine", False),
    ("solvers/pd/kernels/contact.py", "physics/colliders/ColliderKind", True),
    ("solvers/pd/kernels/contact.py", "physics/model", False),
    ("solvers/pd/kernels/contact.py", "solvers/pd/options", False),
    ("solvers/pd/solver.py", "solvers/pd/kernels/step_kernels", True),
    ("solvers/pd/solver.py", "scene/sim", False),
    ("io/meshes.py", "geometry/patches", False),
    ("io/frep_format.py", "geometry/patches", True),
    ("io/meshes.py", "physics/model", False),
    ("io/meshes.py", "physics/materials/Material", True),
    ("viewer/server.py", "solvers/pd", True),
    ("viewer/server.py", "cli/app", False),
    ("topology.py", "errors/FrepdInputError", True),
])
def test_the_rules_read_from_the_table(source, target, allowed):
    assert permitted(SOURCE / source, target) is allowed
