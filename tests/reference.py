"""Independent float64 references (numpy/scipy) for the tests."""

import numpy as np


def svd_polar(G: np.ndarray) -> np.ndarray:
    """Rotation of the polar decomposition by SVD, proper (det +1), for (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(G)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def strain_energy(rest: np.ndarray, tets: np.ndarray, q: np.ndarray, weight_density: float) -> float:
    """Σ (s V / 2) ‖G - R‖² with R from an SVD polar decomposition."""
    Dm = np.stack([rest[tets[:, k]] - rest[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    Ds = np.stack([q[tets[:, k]] - q[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    V = np.abs(np.linalg.det(Dm)) / 6
    G = Ds @ np.linalg.inv(Dm)
    return float((0.5 * weight_density * V * ((G - svd_polar(G)) ** 2).sum(axis=(1, 2))).sum())


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((3, 3)))
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q
