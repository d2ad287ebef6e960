"""``frepd sweep`` (variants of a scene as Ray tasks) and ``frepd report`` (plots of a sweep)."""

from __future__ import annotations

from pathlib import Path

import typer

from frepd.cli.app import app, console, guard


@app.command()
def sweep(
    sweep_file: Path = typer.Argument(..., metavar="SWEEP.toml", help="The sweep file (docs/sweeps.md)."),
    out: Path = typer.Option(..., "--out", help="Sweep folder: runs/<variant>/, results.parquet, report."),
    address: str | None = typer.Option(None, help="Ray cluster to join: auto (started on this machine with "
                                                  "ray start) or HOST:PORT; without it a local Ray is started."),
    max_parallel: int | None = typer.Option(None, min=1, help="Most variants in flight (default: the Ray "
                                                              "cluster's CPUs, or GPUs with cuda)."),
    device: str = typer.Option("auto", help="cpu, cuda (one GPU per task) or auto (cuda when the cluster "
                                            "has GPUs)."),
    report: bool = typer.Option(False, "--report", help="Also write report.png and report.html."),
) -> None:
    """Run every variant of a sweep file as a Ray task; finished variants of an earlier run of the
    same command are skipped, Ctrl-C stops cleanly."""
    from frepd.io.atomic import check_output_path
    from frepd.sweep.runner import ray_session, require_ray, run_sweep, task_device
    from frepd.sweep.spec import expand, load_sweep
    from frepd.sweep.variant import SceneWork

    def action():
        spec = load_sweep(sweep_file)
        check_output_path(out, option="--out", directory=True)
        require_ray()
        work = SceneWork(spec, expand(spec))
        with ray_session(address), _VariantBar() as bar:
            outcome = run_sweep(spec, out, work, device=task_device(device), max_parallel=max_parallel,
                                progress=bar.update)
        state = "stopped by Ctrl-C" if outcome.interrupted else "done"
        console.print(f"{state}: {outcome.total} variants, {outcome.finished} finished, {outcome.failed} failed, "
                      f"{outcome.skipped} skipped (finished before); table {outcome.table}", highlight=False)
        if report:
            _write_report(out)
        if outcome.interrupted:
            raise typer.Exit(code=130)

    guard(action)


@app.command("report")
def report_command(
    sweep_dir: Path = typer.Argument(..., metavar="DIR", help="A folder written by frepd sweep --out DIR."),
) -> None:
    """Plot the figures of a sweep against its swept parameters: DIR/report.png, DIR/report.html."""
    guard(lambda: _write_report(sweep_dir))


def _write_report(sweep_dir: Path) -> None:
    from frepd.sweep.report import write_report

    png, page = write_report(sweep_dir)
    console.print(f"wrote {png} and {page}", highlight=False)


class _VariantBar:
    """A Rich progress bar over variants: done of total, running, failed, elapsed and ETA. Variants
    skipped as finished before count as done from the start, so they do not distort the ETA."""

    def __enter__(self) -> _VariantBar:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(TextColumn("variants"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[running]} running, {task.fields[failed]} failed"),
                                 TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console)
        self.progress.__enter__()
        self.task = None
        return self

    def update(self, done: int, running: int, failed: int, total: int) -> None:
        if self.task is None:
            self.task = self.progress.add_task("variants", total=total, completed=done, running=running,
                                               failed=failed)
        self.progress.update(self.task, completed=done, running=running, failed=failed)

    def __exit__(self, *exc) -> None:
        self.progress.__exit__(*exc)
