"""Running a sweep on Ray: every variant is one Ray task that writes its run directory in a
temporary folder of the node it runs on and returns the files and its summary to the driver; the
driver writes ``DIR/runs/<variant id>/`` (renamed into place when complete) and the results table
after every variant, so an interrupted sweep loses only the variants in flight and the next run of
the same command skips every finished one."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import socket
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from frepd.errors import FrepdInputError
from frepd.io.atomic import write_json_atomic
from frepd.sweep.results import make_row, read_results, write_results
from frepd.sweep.spec import SweepSpec, Variant, expand

# work(variant, run_dir, device) -> summary dict of frepd run ("status", "reason", figures); it runs
# on a Ray worker and writes the variant's run directory into run_dir (an empty folder).
Work = Callable[[Variant, Path, str], dict[str, Any]]
# progress(done, running, failed, total): done counts finished, failed and skipped variants.
Progress = Callable[[int, int, int, int], None]


@dataclass
class SweepOutcome:
    """What a sweep did: variant counts, whether Ctrl-C stopped it, and the table written."""

    total: int
    finished: int
    failed: int
    skipped: int
    interrupted: bool
    table: Path


def require_ray():
    """The ray module, or FrepdInputError saying which extra installs it."""
    try:
        import ray
    except ImportError:
        raise FrepdInputError("frepd sweep runs its variants on Ray, which is not installed; "
                              "install the cluster extra: pip install 'frepd[cluster]'") from None
    return ray


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None,
                temp_dir: str | Path | None = None) -> Iterator[Any]:
    """Connect to Ray for the duration of the block and shut it down afterwards.

    ``address`` None starts a local Ray with ``num_cpus`` (default: the cores of this machine or
    container, as Ray detects them) whose files go to ``temp_dir`` (default: Ray's own); "auto"
    joins the cluster started on this machine with ``ray start``; "HOST:PORT" joins that head
    node (``ray://HOST:10001`` for Ray Client); an address nobody answers is a FrepdInputError
    within seconds. Workers' output stays in Ray's log files so the progress bar stays readable.
    When this process is already connected (``ray.init`` called by the caller), that connection
    is used and left open."""
    ray = require_ray()
    if address is not None and address != "auto":
        _check_reachable(address)
    if ray.is_initialized():
        yield ray
        return
    quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING,
             "configure_logging": True}
    try:
        if address is None:
            ray.init(num_cpus=num_cpus, _temp_dir=None if temp_dir is None else str(temp_dir), **quiet)
        else:
            quiet.pop("include_dashboard")  # a property of the cluster, not of this driver
            ray.init(address=address, **quiet)
    except ConnectionError as exc:
        raise FrepdInputError(f"--address {address}: no Ray cluster reachable ({exc}); start one with "
                              "'ray start --head' or leave --address out for a local Ray") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _check_reachable(address: str) -> None:
    """Fail in seconds, not minutes (Ray retries a dead address for a long time): the head's port
    must accept a connection."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise FrepdInputError(f"--address {address}: give auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:
        raise FrepdInputError(f"--address {address}: no Ray head answers there ({exc.strerror or exc}); start one "
                              "with 'ray start --head' or leave --address out for a local Ray") from None


def task_device(device: str) -> str:
    """The device the tasks simulate on: "auto" becomes "cuda" when the Ray cluster has GPUs,
    else "cpu"; "cpu" is kept, "cuda" too where the cluster has a GPU (else FrepdInputError: the
    tasks would wait forever). Needs a connected Ray."""
    if device not in ("auto", "cpu", "cuda"):
        raise FrepdInputError(f"--device {device}: a sweep runs on cpu, cuda or auto")
    gpus = require_ray().cluster_resources().get("GPU", 0)
    if device == "cuda" and gpus < 1:
        raise FrepdInputError("--device cuda: the Ray cluster has no GPUs, so no task could start; use --device cpu "
                              "or join GPU machines with ray start")
    if device != "auto":
        return device
    return "cuda" if gpus >= 1 else "cpu"


def run_sweep(spec: SweepSpec, out_dir: str | Path, work: Work, *, device: str = "cpu",
              max_parallel: int | None = None, progress: Progress | None = None) -> SweepOutcome:
    """Run every variant of ``spec`` that has not finished yet in ``out_dir`` as a Ray task and
    write ``out_dir/runs/<id>/`` and the results table. A task asks for one GPU on "cuda", else
    one CPU; at most ``max_parallel`` are in flight (default: the cluster's CPUs, or GPUs, when
    the sweep starts). A variant whose task raises or reports "failed" is recorded with its
    reason and the sweep goes on. Ctrl-C cancels the tasks in flight and writes the table of what
    finished. Needs a connected Ray (:func:`ray_session`)."""
    ray = require_ray()
    variants = expand(spec)
    out = Path(out_dir)
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    for staging in runs.glob(".*"):  # half-written run directories of a driver that was killed
        shutil.rmtree(staging, ignore_errors=True)
    previous = {row["variant"]: row for row in read_results(out)}
    rows: dict[str, dict[str, Any]] = {}
    todo: list[Variant] = []
    for variant in variants:
        row = previous.get(variant.id)
        if row is not None and row["status"] == "finished" and (runs / variant.id).is_dir():
            rows[variant.id] = row
        else:
            todo.append(variant)
    skipped = len(rows)
    resources = {"num_gpus": 1, "num_cpus": 0} if device == "cuda" else {"num_cpus": 1}
    task = ray.remote(_variant_task).options(max_retries=0, **resources)
    work_ref = ray.put(work)
    # In flight = running: more would only queue inside Ray and show as running on the progress bar.
    capacity = int(ray.cluster_resources().get("GPU" if device == "cuda" else "CPU", 1))
    limit = max_parallel or max(capacity, 1)
    pending: dict[Any, Variant] = {}
    failed = 0
    interrupted = False

    def save() -> Path:
        return write_results(out, [rows[v.id] for v in variants if v.id in rows])

    def report() -> None:
        if progress is not None:
            progress(len(rows), len(pending), failed, len(variants))

    try:
        queue = deque(todo)
        report()
        while queue or pending:
            while queue and len(pending) < limit:
                variant = queue.popleft()
                pending[task.remote(work_ref, variant, device)] = variant
            report()
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in ready:
                variant = pending.pop(ref)
                try:
                    summary, files = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died (out of memory, node lost)
                    summary, files = {"status": "failed", "reason": _one_line(exc)}, {}
                _write_run_dir(runs / variant.id, files, spec, variant, summary)
                rows[variant.id] = make_row(variant.id, variant.overrides, summary, f"runs/{variant.id}")
                failed += summary.get("status") != "finished"
                save()
                report()
    except KeyboardInterrupt:
        interrupted = True
        for ref in pending:
            ray.cancel(ref, force=True)
        pending.clear()
    table = save()
    finished = sum(row["status"] == "finished" for row in rows.values()) - skipped
    return SweepOutcome(len(variants), finished, failed, skipped, interrupted, table)


def _variant_task(work: Work, variant: Variant, device: str) -> tuple[dict[str, Any], dict[str, bytes]]:
    """Runs on a Ray worker: ``work`` in a fresh temporary run directory; returns the summary
    (with the task's wall time) and the run directory's files (relative path -> bytes). An
    exception becomes a "failed" summary whose reason is its message."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="frepd-variant-") as tmp:
        run_dir = Path(tmp) / "run"
        run_dir.mkdir()
        try:
            summary = dict(work(variant, run_dir, device))
        except Exception as exc:
            logging.getLogger("frepd.sweep").warning("variant failed:\n%s", traceback.format_exc())
            summary = {"status": "failed", "reason": _one_line(exc)}
        summary["wall_s"] = time.perf_counter() - start
        files = {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}
    return summary, files


def _write_run_dir(target: Path, files: dict[str, bytes], spec: SweepSpec, variant: Variant,
                   summary: dict[str, Any]) -> None:
    """Write a variant's run directory next to ``target`` and rename it into place (an earlier,
    failed attempt is replaced); ``variant.json`` records the scene, the overrides and the outcome."""
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        for name, data in files.items():
            path = staging / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        write_json_atomic(staging / "variant.json", {"variant": variant.id, "scene": spec.scene,
                                                     "overrides": variant.overrides, "status": summary.get("status"),
                                                     "reason": summary.get("reason")}, indent=1)
        if target.exists():
            shutil.rmtree(target)
        os.replace(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."
