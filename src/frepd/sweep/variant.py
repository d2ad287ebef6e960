"""The work of one sweep variant: load the scene with the variant's overrides and run it like
``frepd run``. The scene file and the mesh files it names are read on the driver and travel with
the task as bytes, so a worker on another machine needs frepd installed but not the files."""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path
from typing import Any

from frepd.errors import FrepdInputError
from frepd.sweep.spec import Keep, SweepSpec, Variant


def keep_overrides(keep: Keep) -> dict[str, Any]:
    """Scene ``output`` overrides that stop ``frepd run`` from writing what ``keep`` drops."""
    overrides: dict[str, Any] = {}
    if not keep.video:
        overrides |= {"output.video": False, "output.frames": 0}
    if not keep.meshes:
        overrides |= {"output.meshes": None, "output.usd": False}
    if not keep.states:
        overrides |= {"output.checkpoint_every": 0}
    return overrides


def scene_files(scene) -> dict[str, Path]:
    """The files a validated scene reads: dotted key path (``objects.0.source``) -> absolute path;
    bundled object names are not files and are left out."""
    files = {}
    sources = [(f"objects.{i}.source", o.source) for i, o in enumerate(scene.objects)]
    sources += [(f"colliders.{i}.source", c.source) for i, c in enumerate(scene.colliders) if c.kind == "mesh"]
    for key, source in sources:
        path = Path(source) if Path(source).is_absolute() else scene.base_dir / source
        if path.is_file():
            files[key] = path.resolve()
    return files


class SceneWork:
    """A sweep's per-variant work (a :data:`frepd.sweep.runner.Work`), built on the driver:
    every variant's scene is validated there (an invalid one fails its task with the driver's
    message, which names the real file), and the scene file and every mesh file it names are
    read once and shipped, deduplicated by content."""

    def __init__(self, spec: SweepSpec, variants: list[Variant]):
        from frepd.scene import load_scene

        self.keep = spec.keep
        self.extra = keep_overrides(spec.keep)
        self.scene_name = "scene.toml"
        self.scene_bytes = b""
        self.blobs: dict[str, bytes] = {}  # content hash -> file bytes
        self.sources: dict[str, dict[str, tuple[str, str]]] = {}  # variant -> key -> (hash, file name)
        self.errors: dict[str, str] = {}  # variant -> why its scene is invalid
        for variant in variants:
            try:
                scene = load_scene(spec.scene_source(), {**variant.overrides, **self.extra})
            except FrepdInputError as exc:
                self.errors[variant.id] = str(exc)
                continue
            if not self.scene_bytes:
                self.scene_name, self.scene_bytes = scene.path.name, scene.path.read_bytes()
            keys = {}
            for key, path in scene_files(scene).items():
                data = path.read_bytes()
                digest = hashlib.sha256(data).hexdigest()[:16]
                self.blobs.setdefault(digest, data)
                keys[key] = (digest, path.name)
            self.sources[variant.id] = keys
        if len(self.errors) == len(variants):
            first = next(iter(self.errors.values()))
            raise FrepdInputError(f"every variant of the sweep is invalid, e.g.: {first}")

    def __call__(self, variant: Variant, run_dir: Path, device: str) -> dict[str, Any]:
        """Run ``variant`` into ``run_dir`` on ``device``; returns the run summary."""
        if variant.id in self.errors:
            raise FrepdInputError(self.errors[variant.id])
        from frepd.run import run_scene
        from frepd.scene import load_scene

        _quiet_warp()
        with tempfile.TemporaryDirectory(prefix="frepd-scene-") as tmp:
            folder = Path(tmp)
            scene_file = folder / self.scene_name
            scene_file.write_bytes(self.scene_bytes)
            moved = {}
            for key, (digest, name) in self.sources[variant.id].items():
                path = folder / digest / name
                if not path.exists():
                    path.parent.mkdir()
                    path.write_bytes(self.blobs[digest])
                moved[key] = str(path)
            scene = load_scene(scene_file, {**variant.overrides, **self.extra, **moved})
            summary = run_scene(scene, run_dir, device=device)
        if not self.keep.states:
            (run_dir / "states.npz").unlink(missing_ok=True)
        return summary


def _quiet_warp() -> None:
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
