"""Output files that are either complete or absent: checked before any work starts, written to
a temporary file in the same folder and renamed into place (``os.replace`` is atomic)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from frepd.errors import FrepdInputError


def check_output_path(path: str | Path, suffixes: tuple[str, ...] | None = None,
                      option: str = "--output", directory: bool = False) -> Path:
    """Check that ``path`` can be written before any work starts; returns it as a Path.

    ``suffixes`` (lower case, with the dot) are the accepted file types; ``directory`` asks for
    a folder (created later by the caller). Missing parent folders are fine (they are made when
    the file is written). Raises FrepdInputError naming the option, the path and what to do."""
    p = Path(path)
    if directory:
        if p.exists() and not p.is_dir():
            raise FrepdInputError(f"{option} {p} is a file, not a folder; give a folder path")
    else:
        if p.is_dir():
            raise FrepdInputError(f"{option} {p} is an existing folder; give a file name")
        if suffixes is not None and p.suffix.lower() not in suffixes:
            raise FrepdInputError(f"{option} {p}: unsupported file type '{p.suffix}'; use one of {', '.join(suffixes)}")
    parent = p if directory else p.parent
    while not parent.exists():  # the nearest existing ancestor must be a writable folder
        parent = parent.parent
    if not parent.is_dir():
        raise FrepdInputError(f"{option} {p}: {parent} is a file, so nothing can be written under it")
    try:  # os.access cannot see read-only file systems, or /proc when run as root: try it
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as exc:
        raise FrepdInputError(f"{option} {p}: {_unwritable(parent, exc)}; choose another path") from None
    return p


# File systems that show the kernel's state as files and take no new ones.
KERNEL_FILE_SYSTEMS = ("proc", "sysfs", "cgroup", "cgroup2", "debugfs", "tracefs", "securityfs", "configfs")


def _file_system_type(folder: Path) -> str | None:
    """The type of the file system that holds ``folder`` (Linux's mount table), or None."""
    try:
        mounts = Path("/proc/self/mounts").read_text().splitlines()
    except OSError:
        return None
    target, best, kind = folder.resolve(), None, None
    for line in mounts:
        fields = line.split()
        if len(fields) < 3:
            continue
        point = Path(fields[1].replace("\\040", " "))
        if (point == target or point in target.parents) and (best is None or len(point.parts) > len(best.parts)):
            best, kind = point, fields[2]
    return kind


def _unwritable(folder: Path, exc: OSError) -> str:
    """Why no file can be made in the existing ``folder``, in words, from the OS's refusal."""
    kind = _file_system_type(folder)
    if kind in KERNEL_FILE_SYSTEMS:
        return f"{folder} is on the kernel's {kind} file system, which takes no files"
    if exc.errno == errno.EROFS or os.statvfs(folder).f_flag & os.ST_RDONLY:
        return f"{folder} is on a read-only file system"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"there is no permission to write in the folder {folder}"
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"the disk holding {folder} is full"
    return f"nothing can be written in the folder {folder} ({exc.strerror})"


def temporary_sibling(path: str | Path) -> Path:
    """A new empty file next to ``path`` with the same suffix (its parent folders are made), to
    be renamed onto ``path`` with ``os.replace`` once complete."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=f".part{target.suffix}", dir=target.parent)
    except OSError as exc:
        raise FrepdInputError(f"cannot write '{target}' ({exc.strerror}); choose another path") from None
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a result file gets the usual permissions
    return Path(tmp)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix); on success it replaces ``path``,
    on any exception it is removed and ``path`` is left untouched."""
    tmp_path = temporary_sibling(path)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | Path, data, indent: int | None = None) -> None:
    """Write ``data`` as JSON to ``path`` atomically (compact unless ``indent`` is given)."""
    separators = (",", ":") if indent is None else None
    write_text_atomic(path, json.dumps(data, indent=indent, separators=separators) + "\n")
