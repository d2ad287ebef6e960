"""Polar decomposition through invariants against a float64 SVD reference."""

import numpy as np
import pytest
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import random_rotation, svd_polar

from frepd.precision import kernel_module, types_of


def _kernels(precision: str):
    polar = kernel_module("polar", precision)
    t = types_of(precision)

    @wp.kernel(module="unique")
    def rotations(G: wp.array(dtype=t.Mat33), R: wp.array(dtype=t.Mat33)):
        i = wp.tid()
        R[i] = polar.polar_rotation(G[i])

    @wp.kernel(module="unique")
    def strain(G: wp.array(dtype=t.Mat33), lo: t.Real, hi: t.Real, out: wp.array(dtype=t.Mat33)):
        i = wp.tid()
        out[i] = polar.project_strain(G[i], lo, hi)

    @wp.kernel(module="unique")
    def volume(G: wp.array(dtype=t.Mat33), lo: t.Real, hi: t.Real, out: wp.array(dtype=t.Mat33)):
        i = wp.tid()
        out[i] = polar.project_volume(G[i], lo, hi)

    @wp.kernel(module="unique")
    def membrane(g0: wp.array(dtype=t.Vec3), g1: wp.array(dtype=t.Vec3), lo: t.Real, hi: t.Real,
                 r0: wp.array(dtype=t.Vec3), r1: wp.array(dtype=t.Vec3)):
        i = wp.tid()
        a, b = polar.project_membrane(g0[i], g1[i], lo, hi)
        r0[i] = a
        r1[i] = b

    return t, rotations, strain, volume, membrane


KERNELS = {p: _kernels(p) for p in ("float32", "float64")}


def polar_warp(G: np.ndarray, precision: str = "float64") -> np.ndarray:
    t, rotations, *_ = KERNELS[precision]
    a = wp.array(G, dtype=t.Mat33)
    out = wp.zeros_like(a)
    wp.launch(rotations, len(G), inputs=[a], outputs=[out])
    return out.numpy().astype(np.float64)


def matrices(kind: str, n: int = 400, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = np.stack([random_rotation(rng) for _ in range(n)])
    W = np.stack([random_rotation(rng) for _ in range(n)])
    if kind == "random":
        return rng.standard_normal((n, 3, 3)) + 2 * np.eye(3)
    if kind == "rotated":
        return R
    if kind == "large_stretch":
        s = np.exp(rng.uniform(-1.5, 2.5, (n, 3)))
        return R @ (s[:, :, None] * W)
    if kind == "near_singular":
        s = np.stack([rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n), 10 ** rng.uniform(-6, -2, n)], 1)
        return R @ (s[:, :, None] * W)
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["random", "rotated", "large_stretch", "near_singular"])
def test_invariants_match_svd_float64(kind):
    G = matrices(kind)
    G = G[np.linalg.det(G) > 0]
    R = polar_warp(G)
    assert np.abs(R - svd_polar(G)).max() < 1e-9


@pytest.mark.parametrize("kind", ["random", "rotated", "large_stretch", "near_singular"])
def test_invariants_match_svd_float32(kind):
    G = matrices(kind)
    G = G[np.linalg.det(G) > 0]
    err = np.abs(polar_warp(G, "float32") - svd_polar(G)).max(axis=(1, 2))
    assert np.median(err) < 1e-6 and err.max() < 2e-5


def test_inverted_elements_give_proper_rotations():
    G = matrices("random", seed=4)
    G[:, :, 0] *= -1  # reflect: det < 0
    G = np.concatenate([G, np.zeros((1, 3, 3)), np.diag([1.0, 1.0, 0.0])[None]])
    R = polar_warp(G)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-9)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-9)
    inv = np.linalg.det(G) < 0
    # the closest rotation: the SVD with the smallest singular value's sign flipped
    assert np.abs(R[inv] - svd_polar(G[inv])).max() < 1e-9


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.05, 5.0), min_size=3, max_size=3), st.integers(0, 2**31 - 1))
def test_polar_is_rotation_factor(stretches, seed):
    rng = np.random.default_rng(seed)
    R0, W = random_rotation(rng), random_rotation(rng)
    G = R0 @ np.diag(stretches) @ W
    R = polar_warp(G[None])[0]
    U = R.T @ G
    assert np.allclose(U, U.T, atol=1e-8) and np.all(np.linalg.eigvalsh(0.5 * (U + U.T)) > 0)


@pytest.mark.parametrize("lo, hi", [(0.9, 1.1), (1.0, 1.2), (0.8, 1.0)])
def test_strain_limits_clamp_singular_values(lo, hi):
    """Two-sided and one-sided limits (a bound of 1 must not be taken for the rotation's [1, 1])."""
    t, _, strain, _, _ = KERNELS["float64"]
    G = matrices("large_stretch", 200)
    out = wp.zeros(len(G), dtype=t.Mat33)
    wp.launch(strain, len(G), inputs=[wp.array(G, dtype=t.Mat33), lo, hi], outputs=[out])
    P = out.numpy()
    U, s, Vt = np.linalg.svd(G)
    expected = U @ (np.clip(s, lo, hi)[:, :, None] * Vt)
    assert np.abs(P - expected).max() < 1e-9


def test_volume_projection_reaches_limits():
    t, _, _, volume, _ = KERNELS["float64"]
    G = matrices("large_stretch", 200)
    out = wp.zeros(len(G), dtype=t.Mat33)
    wp.launch(volume, len(G), inputs=[wp.array(G, dtype=t.Mat33), 0.95, 1.05], outputs=[out])
    det = np.linalg.det(out.numpy())
    assert np.all((det > 0.95 - 1e-7) & (det < 1.05 + 1e-7))
    inside = (np.linalg.det(G) > 0.95) & (np.linalg.det(G) < 1.05)
    assert np.allclose(out.numpy()[inside], G[inside])
    # collapsed and inverted elements get a bounded target on the set (no Newton blow-up)
    flat = np.stack([np.diag([1.0, 1.0, 1e-3]), np.diag([0.01, 0.01, -0.01]), -np.eye(3), np.zeros((3, 3))])
    wp.launch(volume, len(flat), inputs=[wp.array(flat, dtype=t.Mat33), 1.0, 1.0], outputs=[out])
    P = out.numpy()[: len(flat)]
    assert np.allclose(np.linalg.det(P), 1.0) and np.abs(P).max() <= 1.0 + 1e-12


@pytest.mark.parametrize("limits", [(1.0, 1.0), (0.9, 1.2)])
def test_membrane_projection_matches_svd(limits):
    t, _, _, _, membrane = KERNELS["float64"]
    rng = np.random.default_rng(5)
    G = rng.standard_normal((300, 3, 2))
    outs = [wp.zeros(len(G), dtype=t.Vec3) for _ in range(2)]
    wp.launch(membrane, len(G), inputs=[wp.array(G[:, :, 0], dtype=t.Vec3), wp.array(G[:, :, 1], dtype=t.Vec3),
                                        *limits], outputs=outs)
    P = np.stack([o.numpy() for o in outs], axis=2)
    U, s, Vt = np.linalg.svd(G, full_matrices=False)
    expected = U @ (np.clip(s, *limits)[:, :, None] * Vt)
    assert np.abs(P - expected).max() < 1e-8


def closest_with_product(s: np.ndarray, target: float) -> np.ndarray:
    """The closest (Euclidean) positive x to s with Πx = target, by Lagrange: x_k - s_k = c/x_k, so
    x_k = (s_k + sqrt(s_k² + 4c)) / 2 with c found by bisection (Πx grows with c)."""
    def x_of(c):
        return 0.5 * (s + np.sqrt(s * s + 4 * c))
    low, high = -0.25 * np.min(s * s), 1.0
    while np.prod(x_of(high)) < target:
        high *= 2
    for _ in range(200):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if np.prod(x_of(mid)) < target else (low, mid)
    return x_of(0.5 * (low + high))


@pytest.mark.parametrize("stretches", [(30.0, 1.0, 1 / 40), (40.0, 0.03, 0.9), (0.8, 50.0, 0.02), (100.0, 0.05, 0.16)])
def test_badly_conditioned_volume_projection_reaches_the_limits(stretches):
    """Stretches with λmin/λmax of GᵀG far below the invariants' range take the SVD path: det G
    = 0.75 for diag(30, 1, 1/40) must come back inside [0.95, 1.05], on G's singular vectors, no
    further from G than the closest such matrix (SVD reference, float64) by more than 1 %."""
    t, _, _, volume, _ = KERNELS["float64"]
    rng = np.random.default_rng(8)
    R, W = random_rotation(rng), random_rotation(rng)
    G = R @ np.diag(stretches) @ W.T
    lo, hi = 0.95, 1.05
    volume_before = np.prod(stretches)
    assert 0.25 * lo < volume_before < lo or hi < volume_before < 4 * hi  # outside the limits, inside Newton's range
    assert (min(stretches) / max(stretches)) ** 2 < 1e-6  # below the invariants' ratio in float64: the SVD path
    out = wp.zeros(1, dtype=t.Mat33)
    wp.launch(volume, 1, inputs=[wp.array(G[None], dtype=t.Mat33), lo, hi], outputs=[out])
    P = out.numpy()[0]
    target = min(max(volume_before, lo), hi)
    assert np.linalg.det(P) == pytest.approx(target, rel=1e-7)
    best = R @ np.diag(closest_with_product(np.asarray(stretches), target)) @ W.T
    assert np.linalg.norm(P - G) <= 1.01 * np.linalg.norm(best - G)
    # the same singular vectors: Rᵀ P W is diagonal
    D = R.T @ P @ W
    assert np.abs(D - np.diag(np.diag(D))).max() < 1e-9 * np.abs(D).max()
