"""One Warp kernel source, compiled once per floating-point precision.

Every kernel source (the shared ones in ``frepd/kernels``, the PD solver's own in
``frepd/solvers/pd/kernels``) is written against the aliases returned by :func:`scalar_types`
(``Real``, ``Vec3``, ``Mat33`` ...). :func:`kernel_module` executes that file under the name
``frepd.<package>.<name>_<precision>``, so float32 and float64 become two ordinary Warp
modules: both compile ahead of time for CUDA without overloads.
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
import tempfile
from pathlib import Path
from types import ModuleType, SimpleNamespace

import warp as wp

from frepd.errors import FrepdInputError

PRECISIONS = ("float32", "float64")
SOURCE_ROOT = Path(__file__).parent
SOLVER_KERNELS = "solvers.pd.kernels"  # the PD solver's kernel package, relative to frepd
# Modules with kernels, by their kernel_module names (polar.py holds Warp functions only, compiled
# into constraints; the solver's layout.py, proximity.py, collider_distance.py and reductions'
# functions compile into their users).
KERNEL_MODULES = (
    "constraints", "patches", "render",
    *(f"{SOLVER_KERNELS}.{name}" for name in (
        "prediction", "contact", "first_iterate", "residual", "combine", "reductions", "convergence", "finish",
        "anderson", "coarse", "spectrum", "detection", "bounds", "surface_forces")),
)

_TYPES = {
    "float32": SimpleNamespace(
        Real=wp.float32, Vec2=wp.vec2f, Vec3=wp.vec3f, Vec4=wp.vec4f, Mat22=wp.mat22f, Mat33=wp.mat33f
    ),
    "float64": SimpleNamespace(
        Real=wp.float64, Vec2=wp.vec2d, Vec3=wp.vec3d, Vec4=wp.vec4d, Mat22=wp.mat22d, Mat33=wp.mat33d
    ),
}


def check_precision(precision: str) -> str:
    """Return ``precision`` if it is ``"float32"`` or ``"float64"``, else raise FrepdInputError."""
    if not isinstance(precision, str) or precision not in PRECISIONS:
        raise FrepdInputError(f"precision {precision!r} is not supported; use 'float32' or 'float64'")
    return precision


_warp_notes: list[str] | None = None  # what Warp's native code printed while it started


def init_warp() -> list[str]:
    """Start Warp (once) without its banner, its module-load lines and its native start-up warnings
    (such as "CUDA driver not found") reaching the terminal. Returns those warnings, one per
    line (``frepd info`` shows why CUDA is not usable from them)."""
    global _warp_notes
    wp.config.quiet = True  # no start-up banner
    wp.config.log_level = wp.LOG_WARNING  # no per-module compile/load lines
    if _warp_notes is None:
        with tempfile.TemporaryFile() as captured:
            sys.stderr.flush()
            saved = os.dup(2)
            os.dup2(captured.fileno(), 2)  # the native library writes to file descriptor 2
            try:
                wp.init()
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            captured.seek(0)
            text = captured.read().decode(errors="replace")
        _warp_notes = [line.strip() for line in text.splitlines() if line.strip()]
    return _warp_notes



def check_device(device: str) -> str:
    """Return ``device`` if kernels can run there ("cpu", "cuda", "cuda:N" of a present GPU),
    else raise FrepdInputError saying what exists. Asks Warp whether CUDA is usable before
    touching a CUDA device, so a GPU-less machine gets one sentence, not Warp's driver lines."""
    if not isinstance(device, str) or not re.fullmatch(r"cpu|cuda(:\d+)?", device):
        raise FrepdInputError(f"device {device!r} is not a device name; use 'cpu', 'cuda' or 'cuda:N'")
    if device == "cpu":
        return device
    init_warp()
    if not wp.is_cuda_available():
        raise FrepdInputError(f"device '{device}' needs a CUDA GPU, and none is usable here (`frepd info` says why); "
                              "run on the CPU: device 'cpu' (--device cpu)")
    count = wp.get_cuda_device_count()
    if ":" in device and int(device.split(":")[1]) >= count:
        raise FrepdInputError(f"device '{device}' does not exist: this machine has {count} CUDA device(s), "
                              f"cuda:0 to cuda:{count - 1}")
    return device


def resolve_device(device: str) -> str:
    """'auto' → 'cuda' when a CUDA device is usable, else 'cpu'; other names are checked by
    :func:`check_device`. Starts Warp quietly."""
    init_warp()
    if device == "auto":
        return "cuda" if wp.is_cuda_available() else "cpu"
    return check_device(device)


def precision_of(module_name: str) -> str:
    """The precision a kernel module was loaded for, read from its name suffix."""
    suffix = module_name.rsplit("_", 1)[-1]
    if suffix not in PRECISIONS:
        raise ImportError(
            f"{module_name} is a kernel source; load it with frepd.precision.kernel_module(name, precision)"
        )
    return suffix


def scalar_types(module_name: str) -> SimpleNamespace:
    """Warp scalar, vector and matrix types for the precision encoded in ``module_name``."""
    return _TYPES[precision_of(module_name)]


def types_of(precision: str) -> SimpleNamespace:
    """Warp types (Real, Vec3, Mat33, ...) of ``precision``."""
    return _TYPES[check_precision(precision)]


def kernel_module(name: str, precision: str) -> ModuleType:
    """Import a kernel source compiled for ``precision``: ``name`` is a file of ``frepd/kernels``
    ("constraints"), or a dotted path relative to ``frepd`` ("solvers.pd.kernels.combine")."""
    check_precision(precision)
    path = name if "." in name else f"kernels.{name}"
    key = f"frepd.{path}_{precision}"
    module = sys.modules.get(key)
    if module is None:
        spec = importlib.util.spec_from_file_location(key, SOURCE_ROOT.joinpath(*path.split(".")).with_suffix(".py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return module
