"""The child process that runs a native tetrahedralizer (TetGen or fTetWild).

A crash inside the native library (``free(): invalid next size`` on a bad surface) then ends
this process only, and the files those libraries leave in their working folder stay in the
caller's temporary directory. Run as ``python -m frepd.io.mesher_process MESHER IN.npz OUT.npz``:
IN holds ``vertices`` and ``faces`` (and ``quality``), OUT receives ``nodes`` and ``tets``, or
``error`` (the library's message) when it refused the surface."""

from __future__ import annotations

import sys

import numpy as np


def run_tetgen(V: np.ndarray, F: np.ndarray, quality: bool) -> tuple[np.ndarray, np.ndarray]:
    """TetGen's constrained tetrahedralization of the closed surface V (N×3, m) with faces F (M×3 vertex
    indices), the surface never split; ``quality`` adds inner Steiner points for element quality. Returns (nodes
    K×3 in V's units, tets T×4)."""
    import tetgen

    nodes, elems, *_ = tetgen.TetGen(V, F.astype(np.int32)).tetrahedralize(
        plc=True, nobisect=True, quality=quality, quiet=True)
    return nodes, elems


def run_ftetwild(V: np.ndarray, F: np.ndarray, quality: bool) -> tuple[np.ndarray, np.ndarray]:
    """fTetWild optimizes element quality always; ``quality`` is accepted for a common signature.
    Its result differs from run to run (even on one thread), which is why `frepd make` stores it inline."""
    import wildmeshing

    mesher = wildmeshing.Tetrahedralizer(stop_quality=10, epsilon=1e-3, edge_length_r=0.05)
    mesher.set_mesh(V, F.astype(np.int32))
    mesher.tetrahedralize()
    nodes, elems, *_ = mesher.get_tet_mesh()
    return nodes, elems


RUNNERS = {"tetgen": run_tetgen, "ftetwild": run_ftetwild}


def main(argv: list[str]) -> int:
    """Run the mesher of argv = [MESHER, IN.npz, OUT.npz] (see the module docstring); returns the exit code, 0
    also when the library refused the surface (OUT then holds ``error``)."""
    mesher, source, target = argv
    data = np.load(source)
    try:
        nodes, tets = RUNNERS[mesher](data["vertices"], data["faces"], bool(data["quality"]))
    except RuntimeError as exc:  # the libraries' way of refusing a surface
        np.savez(target, error=np.array(str(exc).strip() or type(exc).__name__))
        return 0
    np.savez(target, nodes=np.asarray(nodes, dtype=np.float64), tets=np.asarray(tets, dtype=np.int64))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
