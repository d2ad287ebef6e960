"""The results table of a sweep: one row per variant, ``DIR/results.parquet`` (``results.csv``
when pyarrow is not installed). Columns: ``variant`` (id), ``status``, ``reason``, one column per
overridden scene key (its dotted path; lists and tables as JSON text), then the summary figures
:data:`FIGURES` and ``run_dir`` (relative to DIR)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from frepd.io.atomic import atomic_path, write_text_atomic

# Summary figures copied from each variant's summary.json (frepd run): frames written, mean
# simulation time per frame (ms), mean PD iterations per step, total energy at the last frame (J);
# wall_s is the task's wall-clock time (s), scene building included.
FIGURES = ("frames", "mean_sim_ms_per_frame", "mean_iterations", "final_energy", "wall_s")
COLUMNS_BEFORE = ("variant", "status", "reason")
COLUMNS_AFTER = (*FIGURES, "run_dir")


def have_pyarrow() -> bool:
    """Whether pyarrow is installed (the table is then Parquet, else CSV)."""
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True


def results_path(out_dir: str | Path) -> Path:
    """Where the table of ``out_dir`` is (or will be) written."""
    return Path(out_dir) / ("results.parquet" if have_pyarrow() else "results.csv")


def make_row(variant_id: str, overrides: dict[str, Any], summary: dict[str, Any], run_dir: str) -> dict[str, Any]:
    """The table row of one variant from its overrides and its run summary."""
    row: dict[str, Any] = {"variant": variant_id, "status": summary.get("status", "failed"),
                           "reason": summary.get("reason")}
    row.update({key: _cell(value) for key, value in overrides.items()})
    row.update({name: summary.get(name) for name in FIGURES})
    row["run_dir"] = run_dir
    return row


def write_results(out_dir: str | Path, rows: list[dict[str, Any]]) -> Path:
    """Write ``rows`` (dicts with the same override keys) atomically; returns the file."""
    path = results_path(out_dir)
    columns = _columns(rows)
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pylist([{c: row.get(c) for c in columns} for row in rows])
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
    else:
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
        write_text_atomic(path, text.getvalue())
    return path


def read_results(out_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of the table in ``out_dir`` (Parquet or CSV; CSV cells are text), or [] when there
    is none yet."""
    out = Path(out_dir)
    if (out / "results.parquet").is_file() and have_pyarrow():
        import pyarrow.parquet as pq

        return pq.read_table(out / "results.parquet").to_pylist()
    if (out / "results.csv").is_file():
        with open(out / "results.csv", newline="", encoding="utf-8") as f:
            return [{k: (v if v != "" else None) for k, v in row.items()} for row in csv.DictReader(f)]
    return []


def override_columns(rows: list[dict[str, Any]]) -> list[str]:
    """The overridden scene keys present in ``rows`` (every column that is not a fixed one)."""
    fixed = {*COLUMNS_BEFORE, *COLUMNS_AFTER}
    return [c for c in _columns(rows) if c not in fixed]


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    keys: dict[str, None] = {}
    for row in rows:
        keys.update(dict.fromkeys(row))
    middle = [k for k in keys if k not in COLUMNS_BEFORE and k not in COLUMNS_AFTER]
    return [*COLUMNS_BEFORE, *middle, *COLUMNS_AFTER]


def _cell(value: Any) -> Any:
    return value if isinstance(value, bool | int | float | str) or value is None else json.dumps(value)
