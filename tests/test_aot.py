"""Every kernel module compiles for CUDA ahead of time (sm_80, sm_90); no GPU needed."""

from pathlib import Path

import pytest
import warp as wp

import frepd
from frepd.precision import KERNEL_MODULES, PRECISIONS, kernel_module

KERNEL_DIRS = ("kernels", "solvers/pd/kernels")
pytestmark = pytest.mark.slow  # compiles every kernel module for CUDA


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_kernel_module_compiles_for_cuda(name, precision, tmp_path):
    module = kernel_module(name, precision)
    artifacts = wp.compile_aot_module(module, arch=[80, 90], module_dir=tmp_path)
    assert len(artifacts) == 2 and all(p.exists() and p.stat().st_size > 0 for p in artifacts)
    assert {p.suffixes[-2] for p in artifacts} == {".sm80", ".sm90"}


def test_every_kernel_source_is_listed():
    """KERNEL_MODULES names every source with a kernel, shared or the solver's own."""
    root = Path(frepd.__file__).parent
    sources = {p for folder in KERNEL_DIRS for p in (root / folder).glob("*.py") if "@wp.kernel" in p.read_text()}
    listed = {root.joinpath(*(n if "." in n else f"kernels.{n}").split(".")).with_suffix(".py") for n in KERNEL_MODULES}
    assert sources == listed
