"""Ray casting: analytic depth, exact against mesh path, determinism, and odd scenes."""

import numpy as np
import trimesh

from frepd.geometry.field import PatchField
from frepd.geometry.generate import grid_shell, paper_test_object, random_perturbations, solid_object
from frepd.geometry.patches import PatchObject
from frepd.geometry.tessellate import Tessellator
from frepd.render.camera import Camera
from frepd.render.renderer import MeshRenderer, PatchRenderer

W, H = 96, 72


def camera_rays(camera: Camera, width: int, height: int) -> np.ndarray:
    f, r, u = camera.basis()
    tan = np.tan(np.radians(camera.fov) / 2)
    px, py = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = f + r * ((2 * px / width - 1) * tan * width / height)[..., None] + u * ((1 - 2 * py / height) * tan)[..., None]
    return d / np.linalg.norm(d, axis=2, keepdims=True)


def test_sphere_of_patches_has_analytic_depth():
    """An icosphere's free-form patches (no perturbations) approximate the unit sphere: the
    depth error is bounded by the polyhedron's deviation from the sphere."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    obj = PatchObject("shell", np.asarray(sphere.vertices), np.asarray(sphere.faces), name="sphere")
    camera = Camera((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov=35.0)
    _, depth = PatchRenderer([PatchField(obj, "cpu", "float64")], shadows=False).render(W, H, camera, supersample=1)
    d = camera_rays(camera, W, H)
    o = np.array(camera.eye)
    b = d @ o
    disc = b**2 - (o @ o - 1.0)
    hit = disc > 0
    t_sphere = np.where(hit, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    # faces lie inside the sphere by at most 1 - inradius distance
    centers = sphere.triangles_center
    sagitta = 1.0 - np.min(np.abs((centers * sphere.face_normals).sum(1)))
    facing = hit & (-(b + np.sqrt(np.maximum(disc, 0))) > 0) & (np.abs(b) / np.linalg.norm(o) > 0.0)
    normal_dot = np.abs(((o + d * t_sphere[..., None]) * d).sum(2))
    good = facing & (normal_dot > 0.5)
    assert good.sum() > 0.3 * hit.sum()
    assert np.isfinite(depth[good]).all()
    err = depth[good] - t_sphere[good]
    assert err.min() > -1e-6 and err.max() < sagitta / 0.5 + 1e-6
    assert np.all(np.isinf(depth[~hit]))


def deformed_object():
    obj = paper_test_object(3)
    field = PatchField(obj, "cpu", "float32")
    V = obj.vertices
    q = V.copy()
    q[:, 1] += 0.15 * np.sin(5 * V[:, 0]) * np.cos(4 * V[:, 2])
    q[:, 0] *= 1.2
    field.update_frames(q)
    return obj, field, q


def test_exact_and_mesh_renders_agree():
    obj, field, q = deformed_object()
    exact = PatchRenderer([field], shadows=False)
    lo, hi = exact.bounds()
    camera = Camera.framing(lo, hi, direction=(0.3, 1.0, 0.5))
    img_a, depth_a = exact.render(160, 120, camera, supersample=1)
    V, F, N = Tessellator(field, 12).mesh()
    img_b, depth_b = MeshRenderer(V, F, N, shadows=False).render(160, 120, camera, supersample=1)
    covered = np.isfinite(depth_a) | np.isfinite(depth_b)
    assert covered.mean() > 0.15
    both = np.isfinite(depth_a) & np.isfinite(depth_b)
    scale = depth_a[np.isfinite(depth_a)].max()
    close = np.zeros_like(both)
    close[both] = np.abs(depth_a[both] - depth_b[both]) < 2e-3 * scale
    agree = (close & both).sum() / covered.sum()
    assert agree >= 0.99, f"only {agree:.3%} of covered pixels agree"


def test_render_is_deterministic_and_shaded():
    _, field, _ = deformed_object()
    renderer = PatchRenderer([field], ground=-0.3)
    a, da = renderer.render(W, H)
    b, db = renderer.render(W, H)
    assert np.array_equal(a, b) and np.array_equal(da, db)
    assert a.std() > 10 and a.dtype == np.uint8 and a.shape == (H, W, 3)


def test_empty_scene_renders_sky_and_ground():
    img, depth = PatchRenderer([], ground=0.0).render(W, H)
    assert np.isinf(depth).all() and img.std() > 1
    img2, depth2 = MeshRenderer(np.zeros((0, 3)), np.zeros((0, 3), int), ground=0.0).render(W, H)
    assert np.isinf(depth2).all()


def test_camera_inside_an_object_does_not_crash():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    vertices = np.vstack([sphere.vertices, [[0.0, 0.0, 0.0]]])
    obj = solid_object(vertices, _tets_of(sphere))
    obj.perturbations = random_perturbations(obj, per_patch=1, amplitude=0.3, seed=1)
    img, depth = PatchRenderer([PatchField(obj)], ground=-2.0).render(W, H, Camera((0.1, 0.0, 0.0), (1.0, 0.2, 0.0)))
    assert np.isfinite(depth).mean() > 0.9  # it sees the inside of the shell around it
    assert img.shape == (H, W, 3)


def _tets_of(mesh):
    """Tetrahedra of a star-shaped closed mesh: each face joined to an interior centre vertex."""
    return np.column_stack([np.full(len(mesh.faces), len(mesh.vertices)), mesh.faces[:, [0, 2, 1]]])


def test_degenerate_deformed_patch_does_not_crash():
    obj = grid_shell((4, 4), cell_size=0.25)
    field = PatchField(obj)
    q = obj.vertices.copy()
    a, b, c = obj.triangles[5]
    q[b] = q[a]
    q[c] = q[a]  # patch 5 collapses to a point
    intact_img, intact_depth = PatchRenderer([PatchField(obj)], ground=-0.5).render(W, H)
    field.update_frames(q)
    img, depth = PatchRenderer([field], ground=-0.5).render(W, H)
    assert img.dtype == np.uint8 and img.shape == (H, W, 3)
    # the other 31 of the 32 patches render as before: the same pixels hit, at the same depths,
    # but for about the collapsed patch's share of the shell
    hit, intact_hit = np.isfinite(depth), np.isfinite(intact_depth)
    assert intact_hit.sum() > 0.05 * hit.size
    same = hit & intact_hit & np.isclose(depth, intact_depth, rtol=1e-4, atol=1e-5)
    assert same.sum() >= 0.9 * intact_hit.sum()
    assert (img[same] == intact_img[same]).all(axis=1).mean() > 0.9
