"""The summary of a finished sweep: ``report.png`` (each figure against each swept parameter, one
line per combination of the other swept parameters, failed variants as red crosses) and
``report.html`` (the picture and the results table)."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from frepd.errors import FrepdInputError
from frepd.io.atomic import atomic_path, write_text_atomic
from frepd.sweep.results import override_columns, read_results

PLOTTED = {"mean_sim_ms_per_frame": "simulation ms / frame", "mean_iterations": "iterations / step",
           "final_energy": "final energy (J)"}
_MAX_LEGEND = 8


def write_report(out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``out_dir/report.png`` and ``out_dir/report.html`` from the results table of the
    sweep in ``out_dir``; returns both paths. Raises FrepdInputError when there is no table."""
    out = Path(out_dir)
    rows = read_results(out)
    if not rows:
        raise FrepdInputError(f"{out} holds no sweep results (results.parquet or results.csv); "
                              "run frepd sweep SWEEP.toml --out DIR first")
    swept = [key for key in override_columns(rows) if len({str(row.get(key)) for row in rows}) > 1]
    png = out / "report.png"
    _plot(rows, swept, png)
    page = out / "report.html"
    write_text_atomic(page, _page(rows, swept, out))
    return png, page


def _plot(rows: list[dict[str, Any]], swept: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = swept or ["variant"]
    fig, axes = plt.subplots(len(PLOTTED), len(columns), figsize=(4.2 * len(columns), 3.0 * len(PLOTTED)),
                             squeeze=False, constrained_layout=True)
    for j, key in enumerate(columns):
        others = [k for k in swept if k != key]
        groups: dict[tuple, list[dict[str, Any]]] = {}
        for row in rows:
            groups.setdefault(tuple(str(row.get(k)) for k in others), []).append(row)
        xs = [_value(row.get(key)) for row in rows]
        numeric = all(isinstance(x, float) for x in xs)
        for i, (figure, label) in enumerate(PLOTTED.items()):
            ax = axes[i][j]
            for group, members in groups.items():
                done = [r for r in members if r["status"] == "finished" and _value(r.get(figure)) is not None]
                if numeric:
                    done.sort(key=lambda r: _value(r.get(key)))
                name = ", ".join(f"{k.rsplit('.', 1)[-1]}={_text(_value(v))}"
                                 for k, v in zip(others, group, strict=True))
                ax.plot([_axis(r.get(key), numeric) for r in done], [_value(r.get(figure)) for r in done],
                        "o-", label=name or None)
            failed = [_axis(r.get(key), numeric) for r in rows if r["status"] != "finished"]
            if failed:
                ax.plot(failed, [0.02] * len(failed), "x", color="red", transform=ax.get_xaxis_transform(),
                        label="failed")
            if numeric and min(xs) > 0 and max(xs) / min(xs) >= 10:
                ax.set_xscale("log")
            ys = [v for r in rows if r["status"] == "finished" and isinstance(v := _value(r.get(figure)), float)]
            if ys and min(ys) > 0 and max(ys) / min(ys) >= 100:
                ax.set_yscale("log")
            ax.set_xlabel(key)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if i == 0 and (1 < len(groups) <= _MAX_LEGEND or failed):
                ax.legend(fontsize=7)
    fig.suptitle(f"{len(rows)} variants, {sum(r['status'] == 'finished' for r in rows)} finished")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def _page(rows: list[dict[str, Any]], swept: list[str], out: Path) -> str:
    columns = ["variant", "status", *swept, *PLOTTED, "reason"]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "\n".join("<tr>" + "".join(f"<td>{html.escape(_text(row.get(c)))}</td>" for c in columns) + "</tr>"
                     for row in rows)
    return (f"<!doctype html>\n<html><head><meta charset='utf-8'><title>frepd sweep {html.escape(out.name)}</title>"
            "<style>body{font-family:sans-serif}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
            "padding:2px 6px;font-size:13px}</style></head><body>\n"
            f"<h1>Sweep {html.escape(str(out))}</h1>\n<img src='report.png' alt='figures against swept parameters'>\n"
            f"<table>\n<tr>{head}</tr>\n{body}\n</table>\n</body></html>\n")


def _value(cell: Any) -> Any:
    """A cell as a float when it is a number (CSV cells are text), else unchanged."""
    if isinstance(cell, bool) or cell is None:
        return cell
    try:
        return float(cell)
    except (TypeError, ValueError):
        return cell


def _axis(cell: Any, numeric: bool) -> Any:
    return _value(cell) if numeric else str(cell)


def _text(cell: Any) -> str:
    if cell is None:
        return ""
    return f"{cell:.4g}" if isinstance(cell, float) else str(cell)
