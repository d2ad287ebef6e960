"""Image and video files: PNG frames, MP4 (H.264 through imageio-ffmpeg) and GIF, each written
to a temporary file and renamed into place, so a failed write leaves nothing behind."""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError
from frepd.io.atomic import atomic_path, temporary_sibling
from frepd.io.meshes import missing_dependency

IMAGE_SUFFIXES = (".png",)
VIDEO_SUFFIXES = (".mp4", ".gif")
MAX_FPS = {".mp4": 240.0, ".gif": 50.0}  # GIF frame times are whole centiseconds: 50 fps = 2 cs
# The largest image side (pixels) anywhere: the CLI's --width/--height, scene files, the renderers.
MAX_IMAGE_SIDE = 8192
IMAGE_SIDE_RULE = f"image sides must lie between 1 and {MAX_IMAGE_SIDE} pixels"


def check_fps(fps: float, suffix: str, option: str = "--fps") -> float:
    """``fps`` (frames per second) as a float if a video of type ``suffix`` can use it."""
    top = MAX_FPS.get(suffix.lower(), MAX_FPS[".mp4"])
    if not (isinstance(fps, int | float) and math.isfinite(fps) and 0 < fps <= top):
        raise FrepdInputError(f"{option} {fps!r}: a {suffix or 'video'} needs a frame rate above 0 and at most "
                              f"{top:g} frames per second")
    return float(fps)


def check_image_size(width: int, height: int, names: tuple[str, str] = ("--width", "--height")) -> tuple[int, int]:
    """(width, height) in pixels if both are integers in [1, MAX_IMAGE_SIDE]; ``names`` name
    them in the message."""
    for name, value in zip(names, (width, height), strict=True):
        if not (isinstance(value, int) and 1 <= value <= MAX_IMAGE_SIDE):
            raise FrepdInputError(f"{name} {value!r}: {IMAGE_SIDE_RULE}")
    return width, height


def write_image(path: str | Path, image: np.ndarray) -> None:
    """An H×W×3 (or ×4) uint8 image to a PNG file, atomically."""
    import imageio.v3 as iio

    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.asarray(image, dtype=np.uint8), extension=Path(path).suffix.lower())


def _even(image: np.ndarray) -> np.ndarray:
    """H.264 in yuv420p needs even sides: an odd last row or column is repeated once."""
    pad_rows, pad_cols = image.shape[0] % 2, image.shape[1] % 2
    if pad_rows or pad_cols:
        image = np.pad(image, ((0, pad_rows), (0, pad_cols), (0, 0)), mode="edge")
    return image


class VideoWriter:
    """Frames appended one by one to an MP4 or GIF (``fps`` frames per second).

    Every frame must have the size of the first; MP4 frames of odd width or height are padded
    to even sides. The file appears at ``path`` only when :meth:`close` finishes a non-empty
    video; on an exception inside a ``with`` block nothing is left behind."""

    def __init__(self, path: str | Path, fps: float = 30.0):
        import imageio.v2 as imageio

        self.path = Path(path)
        self.suffix = self.path.suffix.lower()
        if self.suffix not in VIDEO_SUFFIXES:
            raise FrepdInputError(f"cannot write video '{self.path.name}'; use {', '.join(VIDEO_SUFFIXES)}")
        fps = check_fps(fps, self.suffix, "fps")
        self._tmp = temporary_sibling(self.path)
        try:
            if self.suffix == ".mp4":
                self._writer = imageio.get_writer(self._tmp, format="FFMPEG", fps=fps, codec="libx264", quality=8,
                                                  macro_block_size=1, ffmpeg_log_level="error")
            else:
                self._writer = imageio.get_writer(self._tmp, format="GIF", mode="I", duration=1000.0 / fps, loop=0)
        except ModuleNotFoundError as exc:
            self._tmp.unlink(missing_ok=True)
            raise missing_dependency(exc, f"writing the video '{self.path}'") from None
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self.frames = 0
        self.shape: tuple[int, ...] | None = None

    def append(self, image: np.ndarray) -> None:
        """Add one H×W×3 uint8 frame."""
        image = np.asarray(image, dtype=np.uint8)
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise ValueError(f"video frames must be H×W×3 or H×W×4, got {image.shape}")
        if self.shape is None:
            self.shape = image.shape
        elif image.shape != self.shape:
            raise ValueError(f"video frame {self.frames} is {image.shape}, the first was {self.shape}")
        frame = _even(image[..., :3]) if self.suffix == ".mp4" else image
        try:
            self._writer.append_data(frame)
        except (OSError, BrokenPipeError) as exc:  # ffmpeg stopped: report it, not a pipe traceback
            reason = f" ({exc.strerror})" if exc.strerror else ""
            raise FrepdInputError(f"the video encoder stopped while writing '{self.path}' at frame {self.frames}"
                                  f"{reason}; check free disk space and the image size") from None
        self.frames += 1

    def close(self) -> None:
        """Finish the file and move it into place; refuses to leave an empty video."""
        try:
            self._writer.close()
            if self.frames == 0 or self._tmp.stat().st_size == 0:
                raise FrepdInputError(f"no video was written to '{self.path}' ({self.frames} frames encoded); "
                                      "check the frame size and free disk space")
            os.replace(self._tmp, self.path)
        finally:
            self._tmp.unlink(missing_ok=True)

    def abort(self) -> None:
        """Stop without writing ``path`` (the temporary file is removed)."""
        with contextlib.suppress(Exception):
            self._writer.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
