"""The fused strain + volume kernel writes what the two separate projections write (float64, to
rounding), and both write what the projections written in numpy give (SVD clamping); the
eigenvalue-free rotation of the strain projection equals the polar rotation and an SVD's, and the
volume projection's Newton steps on the stretch matrix equal the same steps on SVD singular values."""

import numpy as np
import pytest
import warp as wp
from conftest import box_tets
from reference import svd_polar

from frepd.physics.builder import ModelBuilder
from frepd.physics.materials import Material
from frepd.physics.surface_contact import ContactSettings
from frepd.precision import kernel_module


def _model(solids, precision="float64"):
    builder = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    builder.set_contact(ContactSettings(self_contact=False))  # one body: the global step alone
    for offset, material in solids:
        X, T = box_tets(3)
        builder.add_solid(X + offset, T, material)
    # the kernels are driven with the model's internal arrays and its element layout per box
    # checked: the user's order keeps both aligned with the host arrays
    return builder.finalize(device="cpu", precision=precision, vertex_order="none")


def _deformed(model, seed: int) -> np.ndarray:
    """A large random deformation: most tets stretched or squeezed, some inverted."""
    rng = np.random.default_rng(seed)
    X = model.rest_positions
    A = np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    return X @ A.T + 0.12 * rng.standard_normal(X.shape)


def _inverted_count(model, q: np.ndarray) -> int:
    T = model.tets
    d = np.linalg.det(np.stack([q[T[:, k]] - q[T[:, 0]] for k in (1, 2, 3)], axis=2))
    return int((d < 0).sum())


def _separate(model, q, c):
    slots = wp.zeros(model.slot_count, dtype=model.types.Vec3)
    energy = wp.zeros(model.constraint_count, dtype=model.types.Real)
    offset = 0
    for group in model.groups:
        d = model.device_groups[group.kind]
        mode = c.STRAIN if group.kind == "strain" else c.VOLUME
        wp.launch(c.project_tets, group.count, device=model.device,
                  inputs=[q, wp.zeros_like(q), d["tets"], d["dm_inv"], d["weights"], d["limits"], mode, offset,
                          model.slot_offsets[group.kind]], outputs=[slots, energy])
        offset += group.count
    return slots.numpy(), energy.numpy()


def _fused(model, q, c):
    strain, volume = model.group("strain"), model.group("volume")
    s, v = model.device_groups["strain"], model.device_groups["volume"]
    index = wp.array(c.volume_index_of(strain.vertices, volume.vertices), dtype=wp.int32, device=model.device)
    slots = wp.zeros(model.slot_count, dtype=model.types.Vec3)
    energy = wp.zeros(model.constraint_count, dtype=model.types.Real)
    wp.launch(c.project_strain_volume, strain.count, device=model.device,
              inputs=[q, wp.zeros_like(q), s["tets"], s["dm_inv"], s["weights"], s["limits"], index, v["weights"],
                      v["limits"], 0, model.slot_offsets["strain"], strain.count, model.slot_offsets["volume"]],
              outputs=[slots, energy])
    return slots.numpy(), energy.numpy()


def proper_svd(G: np.ndarray):
    """G = U diag(s) Vᵀ with det U = det V = +1, the smallest s negative for det G < 0 (numpy, float64)."""
    U, s, Vt = np.linalg.svd(G)
    if np.linalg.det(U) < 0:
        U[:, 2] *= -1
        s[2] *= -1
    if np.linalg.det(Vt) < 0:
        Vt[2] *= -1
        s[2] *= -1
    return U, s, Vt


def reference_projection(G: np.ndarray, kind: str, lo: float, hi: float) -> np.ndarray:
    """The projection of docs/design.md, "Local step", written here: strain clamps the signed
    singular values to [lo, hi] (the rotation for [1, 1]); volume keeps G inside [lo, hi] of det G,
    takes the rotation scaled to the clamped volume far from it (det G / target outside [1/4, 4]),
    and otherwise Newton steps on the singular values to the clamped volume."""
    U, s, Vt = proper_svd(G)
    if kind == "strain":
        return U @ np.diag(np.clip(s, lo, hi)) @ Vt
    volume = np.linalg.det(G)
    target = min(max(volume, lo), hi)
    if volume == target:
        return G
    if not 0.25 * target <= volume <= 4 * target:
        return U @ Vt * target ** (1 / 3)
    return _svd_volume_steps(G, target)


def reference_local_step(model, q: np.ndarray, limits) -> tuple[np.ndarray, np.ndarray]:
    """Slots (forces w (P - G) c_j per tet vertex, vertex 0 taking minus the others' sum) and
    energies ½ w ‖G - P‖² of every tet constraint, in the kernels' layout, from numpy alone."""
    slots = np.zeros((model.slot_count, 3))
    energy = np.zeros(model.constraint_count)
    rest = model.internal_rest_positions
    offset = 0
    for group in model.groups:
        lo, hi = limits[0] if group.kind == "strain" else limits[1]
        for c, (tet, w) in enumerate(zip(group.vertices, group.weights, strict=True)):
            Dm_inv = np.linalg.inv(np.stack([rest[tet[k]] - rest[tet[0]] for k in (1, 2, 3)], axis=1))
            G = np.stack([q[tet[k]] - q[tet[0]] for k in (1, 2, 3)], axis=1) @ Dm_inv
            P = reference_projection(G, group.kind, lo, hi)
            F = w * Dm_inv @ (P - G).T  # row k: the force on vertex k + 1
            base = model.slot_offsets[group.kind] + 4 * c
            slots[base + 1: base + 4] = F
            slots[base] = -F.sum(axis=0)
            energy[offset + c] = 0.5 * w * ((G - P) ** 2).sum()
        offset += group.count
    return slots, energy


@pytest.mark.parametrize("limits", [((1.0, 1.0), (1.0, 1.0)), ((0.9, 1.1), (0.95, 1.05))])
def test_fused_equals_separate_projections(limits):
    strain_limits, volume_limits = limits
    material = Material(youngs_modulus=1e5, poisson_ratio=0.3, strain_limits=strain_limits,
                        volume_limits=volume_limits)
    model = _model([(np.zeros(3), material)])
    c = kernel_module("constraints", "float64")
    for seed in range(3):
        q_host = _deformed(model, seed)
        assert _inverted_count(model, q_host) > 0
        q = wp.array(q_host, dtype=model.types.Vec3)
        slots, energy = _separate(model, q, c)
        fused_slots, fused_energy = _fused(model, q, c)
        assert np.all(np.isfinite(slots)) and energy.min() >= 0 and energy.max() > 0
        np.testing.assert_allclose(fused_slots, slots, rtol=1e-10, atol=1e-10 * np.abs(slots).max())
        np.testing.assert_allclose(fused_energy, energy, rtol=1e-10, atol=1e-10 * energy.max())
        # and both are the projections written in numpy (SVD clamping, float64)
        expected_slots, expected_energy = reference_local_step(model, q_host, limits)
        np.testing.assert_allclose(slots, expected_slots, rtol=0, atol=1e-8 * np.abs(expected_slots).max())
        np.testing.assert_allclose(energy, expected_energy, rtol=1e-8, atol=1e-10 * expected_energy.max())


def test_fused_with_solids_without_volume_constraints():
    """A raw-stiffness solid between two E/ν solids: only their tets get volume constraints."""
    elastic = Material(youngs_modulus=1e5, poisson_ratio=0.45)
    raw = Material(stiffness=1e5)
    model = _model([(np.zeros(3), elastic), (np.array([2.0, 0, 0]), raw), (np.array([4.0, 0, 0]), elastic)])
    c = kernel_module("constraints", "float64")
    index = c.volume_index_of(model.group("strain").vertices, model.group("volume").vertices)
    per_box = len(model.tets) // 3
    assert np.array_equal(index[per_box:2 * per_box], np.full(per_box, -1))
    assert np.array_equal(np.sort(index[index >= 0]), np.arange(2 * per_box))
    q = wp.array(_deformed(model, 7), dtype=model.types.Vec3)
    slots, energy = _separate(model, q, c)
    fused_slots, fused_energy = _fused(model, q, c)
    np.testing.assert_allclose(fused_slots, slots, rtol=1e-10, atol=1e-10 * np.abs(slots).max())
    np.testing.assert_allclose(fused_energy, energy, rtol=1e-10, atol=1e-10 * energy.max())
    expected_slots, expected_energy = reference_local_step(model, q.numpy(), ((1.0, 1.0), (1.0, 1.0)))
    np.testing.assert_allclose(fused_slots, expected_slots, rtol=0, atol=1e-8 * np.abs(expected_slots).max())
    np.testing.assert_allclose(fused_energy, expected_energy, rtol=1e-8, atol=1e-10 * expected_energy.max())


def test_volume_index_refuses_a_volume_tet_without_strain():
    c = kernel_module("constraints", "float64")
    with pytest.raises(ValueError, match="no strain constraint"):
        c.volume_index_of(np.array([[0, 1, 2, 3]]), np.array([[0, 1, 2, 4]]))


def _rotation_kernels(precision: str):
    c = kernel_module("constraints", precision)
    polar = kernel_module("polar", precision)
    t = c.T

    @wp.kernel(module="unique")
    def rotations(G: wp.array(dtype=t.Mat33), fast: wp.array(dtype=t.Mat33), reference: wp.array(dtype=t.Mat33)):
        i = wp.tid()
        fast[i] = c.rotation_without_eigenvalues(G[i])
        reference[i] = polar.polar_rotation(G[i])

    return t, rotations


def test_rotation_without_eigenvalues_equals_the_polar_rotation():
    """Near rotations, large stretches, nearly flat and inverted gradients (the SVD fallback). The
    projections compute in float64 in both precisions' builds (constraints.Wide)."""
    precision, tolerance = "float64", 1e-9
    rng = np.random.default_rng(3)
    n = 600
    Q = np.linalg.qr(rng.standard_normal((n, 3, 3)))[0]
    W = np.linalg.qr(rng.standard_normal((n, 3, 3)))[0]
    s = np.exp(rng.uniform(-1.2, 1.2, (n, 3)))
    s[: n // 6, 2] *= 1e-3  # nearly flat
    s[n // 6: n // 3, 2] *= -1  # inverted
    s[n // 3: n // 2] = 1 + 1e-3 * rng.standard_normal((n // 6, 3))  # near rotations
    G = Q @ (s[:, :, None] * np.transpose(W, (0, 2, 1)))
    t, rotations = _rotation_kernels(precision)
    a = wp.array(G, dtype=t.Mat33)
    fast, reference = wp.zeros_like(a), wp.zeros_like(a)
    wp.launch(rotations, n, inputs=[a], outputs=[fast, reference])
    R = fast.numpy().astype(np.float64)
    np.testing.assert_allclose(R, reference.numpy(), rtol=0, atol=tolerance)
    # inverted elements' rotations are ill-conditioned: the reference factors the rounded input
    np.testing.assert_allclose(R, svd_polar(a.numpy().astype(np.float64)), rtol=0, atol=tolerance)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=10 * tolerance)


def _svd_volume_steps(G: np.ndarray, target: float, steps: int = 20, tolerance: float = 1e-11) -> np.ndarray:
    """polar.volume_newton's iteration on SVD singular values: σ ← σ + c/σ with
    c = -(Πσ - target) Πσ / ‖∇Πσ‖², until Πσ is within tolerance of the target."""
    U, s, Vt = np.linalg.svd(G)
    for _ in range(steps):
        product = s.prod()
        if abs(product - target) <= tolerance * target:
            break
        grad = product / s
        s = s - (product - target) * product / (grad @ grad) / s
    return U @ np.diag(s) @ Vt


def test_volume_newton_equals_the_steps_on_svd_singular_values():
    """Well-conditioned stretches 0.6 … 1.6 (det G / target inside the Newton range)."""
    polar = kernel_module("polar", "float64")
    t = polar.T

    @wp.kernel(module="unique")
    def project(G: wp.array(dtype=t.Mat33), target: t.Real, out: wp.array(dtype=t.Mat33)):
        i = wp.tid()
        out[i] = polar.volume_newton(G[i], polar.polar_rotation(G[i]), target)

    rng = np.random.default_rng(11)
    n = 300
    Q = np.linalg.qr(rng.standard_normal((n, 3, 3)))[0] * np.sign(rng.uniform(-1, 1, (n, 1, 1)))
    Q[np.linalg.det(Q) < 0] *= -1
    W = np.linalg.qr(rng.standard_normal((n, 3, 3)))[0]
    s = rng.uniform(0.6, 1.6, (n, 3))
    G = Q @ (s[:, :, None] * np.transpose(W, (0, 2, 1)))
    out = wp.zeros(n, dtype=t.Mat33)
    wp.launch(project, n, inputs=[wp.array(G, dtype=t.Mat33), 1.0], outputs=[out])
    P = out.numpy()
    expected = np.stack([_svd_volume_steps(g, 1.0) for g in G])
    np.testing.assert_allclose(P, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-10)


@pytest.mark.parametrize("strain", [1e-3, 0.05, 0.4])
def test_float32_models_forces_match_float64_per_tet(strain):
    """A float32 model's local step computes in float64 and stops Newton's method on tr U at an error
    relative to the strain (constraints.TRACE_STRAIN_TOLERANCE): every tet's forces are its float64
    reference's to float32 storage (2e-7 of the tet's largest force), at small and large strains."""
    model = _model([(np.zeros(3), Material(youngs_modulus=1e5, poisson_ratio=0.3))], precision="float32")
    rng = np.random.default_rng(7)
    X = model.rest_positions
    rotation = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    stretch = np.eye(3) + strain * rng.uniform(-1, 1, (3, 3))
    q_host = (X @ (rotation @ (stretch + stretch.T) / 2).T + strain * 0.05 * rng.standard_normal(X.shape))
    q_host = q_host.astype(np.float32).astype(np.float64)
    slots, energy = _separate(model, wp.array(q_host, dtype=model.types.Vec3), kernel_module("constraints", "float32"))
    expected, expected_energy = reference_local_step(model, q_host, ((1.0, 1.0), (1.0, 1.0)))
    per_tet = np.abs(expected).reshape(-1, 4, 3).max(axis=(1, 2))
    error = np.abs(slots - expected).reshape(-1, 4, 3).max(axis=(1, 2))
    assert per_tet.min() > 0 and np.all(error <= 2e-7 * per_tet)
    np.testing.assert_allclose(energy, expected_energy, rtol=2e-7, atol=1e-30)
