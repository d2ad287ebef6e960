"""Image and video files: PNG frames, MP4 (H.264 through imageio-ffmpeg) and GIF."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frepd.errors import FrepdInputError

VIDEO_SUFFIXES = (".mp4", ".gif")


def write_image(path: str | Path, image: np.ndarray) -> None:
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, image)


class VideoWriter:
    """Frames appended one by one to an MP4 or GIF (``fps`` frames per second)."""

    def __init__(self, path: str | Path, fps: float = 30.0):
        import imageio.v2 as imageio

        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in VIDEO_SUFFIXES:
            raise FrepdInputError(f"cannot write video '{self.path.name}'; use {', '.join(VIDEO_SUFFIXES)}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if suffix == ".mp4":
            self._writer = imageio.get_writer(self.path, fps=fps, codec="libx264", quality=8,
                                              macro_block_size=1, ffmpeg_log_level="error")
        else:
            self._writer = imageio.get_writer(self.path, mode="I", duration=1000.0 / fps, loop=0)
        self.frames = 0

    def append(self, image: np.ndarray) -> None:
        self._writer.append_data(np.asarray(image, dtype=np.uint8))
        self.frames += 1

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
