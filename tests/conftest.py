import importlib
import os
import re
from pathlib import Path

import numpy as np
import pytest
import warp as wp
from hypothesis import settings

# Property tests draw the same examples on every run (CI stays repeatable); set
# HYPOTHESIS_PROFILE=explore for fresh random examples.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))
# Tests keep off the user's tuning cache (~/.cache/frepd) unless FREPD_CACHE_DIR names one;
# tests/test_tuning.py points it at temporary folders itself.
os.environ.setdefault("FREPD_CACHE_DIR", "")

wp.config.quiet = True
wp.init()

DATA = Path(__file__).resolve().parent / "data"  # test meshes, with their licence
BUNDLED = Path(__file__).resolve().parents[1] / "src" / "frepd" / "data"
# What a message must never show: a Python exception's class name (JSONDecodeError,
# UnicodeDecodeError, ValidationError, OSError, KeyError, Exception ...) or a traceback.
PYTHON_NAMES = re.compile(r"\b\w*(Error|Exception)\b|Traceback")


def in_words(message: str) -> str:
    """``message``, asserted to name its problem in words, never by a Python exception class."""
    assert not PYTHON_NAMES.search(message), message
    return message


def box_tets(n: int = 3, size=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """A box of n³ cubes, each split into 6 tetrahedra (Kuhn subdivision), centred at 0."""
    g = np.stack(np.meshgrid(*[np.linspace(-0.5, 0.5, n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    g = g * np.asarray(size)
    idx = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    tets = []
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    for i in range(n):
        for j in range(n):
            for k in range(n):
                for p in perms:
                    c = [0, 0, 0]
                    path = [idx(i, j, k)]
                    for axis in p:
                        c[axis] += 1
                        path.append(idx(i + c[0], j + c[1], k + c[2]))
                    tets.append(path)
    return g, np.asarray(tets)


@pytest.fixture(scope="session")
def spot_tets():
    from frepd.io.meshes import load_tet_mesh

    return load_tet_mesh(BUNDLED / "spot_tets.vtk")


def missing_extra(what: str) -> None:
    """Skip a test whose optional extra ``what`` (which tools/setup.sh installs) is missing;
    in CI (CI=true), which installs every extra, fail instead, so a broken install shows."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"{what} is missing, but CI installs it (tools/setup.sh)")
    pytest.skip(f"{what} is missing (tools/setup.sh installs it)")


def require_extra(module: str):
    """The optional module ``module`` (tetgen, wildmeshing, newton, ...), or see :func:`missing_extra`."""
    try:
        return importlib.import_module(module)
    except ImportError:
        missing_extra(f"the Python module {module}")


def _cuda_available() -> bool:
    return wp.is_cuda_available()


def pytest_collection_modifyitems(config, items):
    """``gpu`` tests run only where CUDA is usable."""
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device (run on the device machine)")
    cuda = _cuda_available()
    for item in items:
        if "gpu" in item.keywords and not cuda:
            item.add_marker(skip_gpu)
