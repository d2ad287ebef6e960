"""frepd.intersections against independent references: every triangle pair clipped exactly in
rational arithmetic (brute force, a different algorithm from the checker's edge crossings),
closed forms for boxes, and densely sampled surfaces for distances."""

from fractions import Fraction

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import KDTree

from frepd.errors import FrepdInputError
from frepd.intersections import first_intersection, intersecting_pairs, intersections_by_body, smallest_distance
from frepd.scene.objects import box_grid
from frepd.topology import boundary_faces


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b, strict=True))


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b, strict=True))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _clip(polygon, normal, offset):
    """The part of a convex polygon (a list of points) where normal·x ≤ offset (Sutherland–Hodgman)."""
    kept = []
    for p, q in zip(polygon, polygon[1:] + polygon[:1], strict=True):
        sp, sq = _dot(normal, p) - offset, _dot(normal, q) - offset
        if sp <= 0:
            kept.append(p)
        if sp * sq < 0:
            kept.append(tuple(a + (b - a) * sp / (sp - sq) for a, b in zip(p, q, strict=True)))
    return kept


def _common_part(A, B):
    """Points whose convex hull is A ∩ B (closed triangles, exact rationals); [] when apart."""
    n = _cross(_sub(B[1], B[0]), _sub(B[2], B[0]))
    part = _clip(_clip(list(A), n, _dot(n, B[0])), tuple(-x for x in n), -_dot(n, B[0]))
    for k in range(3):
        outward = _cross(_sub(B[(k + 1) % 3], B[k]), n)
        part = _clip(part, outward, _dot(outward, B[k]))
    return part


def _in_shared(x, shared):
    """Whether x lies on the shared corner or edge ``shared`` (1 or 2 points)."""
    if len(shared) == 1:
        return x == shared[0]
    a, b = shared
    ab, ax = _sub(b, a), _sub(x, a)
    return _cross(ab, ax) == (0, 0, 0) and 0 <= _dot(ab, ax) <= _dot(ab, ab)


def reference_pairs(vertices, triangles):
    """Every intersecting pair (i < j), by brute force over all pairs in exact arithmetic."""
    P = [tuple(Fraction(float(c)) for c in v) for v in vertices]
    found = []
    for i in range(len(triangles)):
        for j in range(i + 1, len(triangles)):
            ti, tj = [int(k) for k in triangles[i]], [int(k) for k in triangles[j]]
            A, B = [P[k] for k in ti], [P[k] for k in tj]
            if any(max(a[d] for a in A) < min(b[d] for b in B) or max(b[d] for b in B) < min(a[d] for a in A)
                   for d in range(3)):
                continue  # boxes apart: an exact shortcut, not the checker's broad phase
            shared = [P[k] for k in set(ti) & set(tj)]
            if len(shared) == 3 or any(not shared or not _in_shared(x, shared) for x in _common_part(A, B)):
                found.append((i, j))
    return found


@st.composite
def soups(draw):
    """Triangles on a small integer grid (many touching, coplanar and shared corners; a third of
    the soups flat), scaled and shifted by powers of two so that float64 arithmetic stays exact."""
    size = draw(st.integers(1, 6))
    count = draw(st.integers(3, 14))
    points = np.array(draw(st.lists(st.tuples(*[st.integers(0, size)] * 3), min_size=count, max_size=count)), float)
    if draw(st.integers(0, 2)) == 0:
        points[:, 2] = 0.0  # all in one plane: the coplanar cases
    triples = draw(st.lists(st.lists(st.integers(0, count - 1), min_size=3, max_size=3, unique=True),
                            min_size=1, max_size=9))
    T = np.array(triples).reshape(-1, 3)
    area = np.cross(points[T[:, 1]] - points[T[:, 0]], points[T[:, 2]] - points[T[:, 0]])
    T = T[(area != 0).any(axis=1)]
    scale, shift = draw(st.sampled_from([(1.0, 0.0), (0.25, 0.0), (0.5, 1024.0), (4.0, -512.0)]))
    return points * scale + shift, T


@settings(max_examples=300, deadline=None)
@given(soups())
def test_random_soups_match_exact_clipping(soup):
    V, T = soup
    assert [tuple(p) for p in intersecting_pairs(V, T)] == reference_pairs(V, T)


def test_float_soup_with_big_triangles_matches_exact_clipping():
    rng = np.random.default_rng(7)
    centers = rng.uniform(0, 1, (150, 1, 3))
    sizes = np.r_[np.full(140, 0.12), np.full(10, 0.9)][:, None, None]  # ten big ones: their own search
    V = (centers + sizes * rng.uniform(-1, 1, (150, 3, 3))).reshape(-1, 3)
    T = np.arange(450).reshape(150, 3)
    expected = reference_pairs(V, T)
    assert len(expected) > 20
    assert [tuple(p) for p in intersecting_pairs(V, T)] == expected


def _scene(*meshes):
    """One vertex/triangle array for several trimesh meshes, with per-triangle body ids."""
    V, T, B, offset = [], [], [], 0
    for body, mesh in enumerate(meshes):
        V.append(np.asarray(mesh.vertices, float))
        T.append(np.asarray(mesh.faces) + offset)
        B.append(np.full(len(mesh.faces), body))
        offset += len(mesh.vertices)
    return np.concatenate(V), np.concatenate(T), np.concatenate(B)


def _box(extents=(1.0, 1.0, 1.0), at=(0.0, 0.0, 0.0), rotation=None):
    box = trimesh.creation.box(extents=extents)
    if rotation is not None:
        box.apply_transform(rotation)
    return box.apply_translation(at)


def _turn(rng):
    """A random rotation (4×4)."""
    return trimesh.transformations.random_rotation_matrix(rand=rng.random(3))


def test_boxes_apart_overlapping_and_nested():
    V, T, B = _scene(_box(), _box(at=(1.1, 0.0, 0.0)))
    assert len(intersecting_pairs(V, T)) == 0
    assert first_intersection(V, T, B, ["a", "b"]) is None
    V, T, B = _scene(_box(), _box(at=(0.6, 0.3, -0.2)))
    between, within = intersections_by_body(V, T, B)
    assert len(between) > 0 and len(within) == 0
    name_a, name_b, point = first_intersection(V, T, B, ["a", "b"])
    assert (name_a, name_b) == ("a", "b")
    assert abs(np.abs(point).max() - 0.5) < 1e-12  # on both boxes' surfaces
    assert abs(np.abs(point - (0.6, 0.3, -0.2)).max() - 0.5) < 1e-12
    V, T, B = _scene(_box(), _box(extents=(0.3, 0.3, 0.3), at=(0.1, -0.1, 0.05)))
    assert len(intersecting_pairs(V, T)) == 0
    inner, outer, vertex = first_intersection(V, T, B, ["outer", "inner"])
    assert (inner, outer) == ("inner", "outer")
    assert np.abs(vertex - (0.1, -0.1, 0.05)).max() == pytest.approx(0.15)


def test_open_surfaces_contain_nothing():
    bowl = trimesh.creation.icosphere(2)
    bowl.update_faces(bowl.face_normals[:, 2] < 0.5)  # the sphere without its top cap: open
    bowl.remove_unreferenced_vertices()
    V, T, B = _scene(bowl, trimesh.creation.icosphere(1, radius=0.2))
    assert first_intersection(V, T, B, ["bowl", "ball"]) is None


def test_closed_meshes_do_not_touch_themselves():
    assert len(intersecting_pairs(*_scene(trimesh.creation.icosphere(3))[:2])) == 0
    assert len(intersecting_pairs(*_scene(_box())[:2])) == 0
    vertices, tets = box_grid((4, 3, 5), (0.4, 0.3, 0.5))
    assert len(intersecting_pairs(vertices, boundary_faces(tets))) == 0  # flat faces of many triangles


def _strip(centerline):
    """A strip of width 1 (along y) over a polyline in the xz plane, one square per segment."""
    x, z = np.asarray(centerline, float).T
    V = np.stack([np.repeat(x, 2), np.tile([0.0, 1.0], len(x)), np.repeat(z, 2)], axis=1)
    k = 2 * np.arange(len(x) - 1)[:, None]
    return V, np.concatenate([k + [0, 2, 1], k + [1, 2, 3]])


def test_folded_strip_passes_through_itself():
    flat = [(x, 0.0) for x in np.linspace(-2, 2, 9)]
    up, back = [(2.0, 0.5), (2.0, 1.0)], [(x, 1.0) for x in np.linspace(1.5, 0.25, 6)]
    down = [(0.25, z) for z in (1 / 3, -1 / 3, -1.0)]
    V, T = _strip(flat + up + back + down)
    pairs = intersecting_pairs(V, T)
    assert len(pairs) > 0
    assert not (T[pairs[:, 0], :, None] == T[pairs[:, 1], None, :]).any()  # none adjacent
    name_a, name_b, point = first_intersection(V, T, np.zeros(len(T), int), ["strip"])
    assert (name_a, name_b) == ("strip", "strip")
    assert abs(point[0] - 0.25) < 1e-12 and abs(point[2]) < 1e-12 and 0 <= point[1] <= 1  # where it crosses
    V, T = _strip(flat + up + back)
    assert len(intersecting_pairs(V, T)) == 0


def test_neighbours_count_only_away_from_what_they_share():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.2, 0.2, 0], [0.5, 0.5, 0.5], [0.3, 0.1, -1],
                  [-1, 0.5, 1]])
    assert len(intersecting_pairs(V, [[0, 1, 2], [1, 3, 2]])) == 0  # an edge, opposite sides
    assert len(intersecting_pairs(V, [[0, 1, 2], [1, 4, 2]])) == 1  # an edge, folded flat onto it
    point = first_intersection(V, [[0, 1, 2], [1, 4, 2]], [0, 0], ["fold"])[2]
    assert point[2] == 0 and point[0] > 0.2 and point[1] > 0.2 and point.sum() < 1 - 1e-3  # inside both, off the edge
    assert len(intersecting_pairs(V, [[0, 1, 2], [1, 2, 5]])) == 0  # an edge, a crease
    assert len(intersecting_pairs(V, [[0, 1, 2], [0, 5, 7]])) == 0  # a corner, apart elsewhere
    assert len(intersecting_pairs(V, [[0, 1, 2], [0, 5, 6]])) == 1  # a corner, crossing elsewhere
    point = first_intersection(V, [[0, 1, 2], [0, 5, 6]], [0, 1], ["a", "b"])[2]
    assert np.abs(point - (0.5 - 0.2 / 3, 0.5 - 0.4 / 3, 0)).max() < 1e-12  # where edge 5–6 pierces z = 0


def test_coplanar_triangles_count_where_they_overlap():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.1, 0.1, 0], [0.6, 0.1, 0], [0.1, 0.6, 0], [-0.5, 0.5, 0],
                  [0.5, -0.5, 0], [-0.5, -0.5, 0], [2, 2, 0], [3, 2, 0], [2, 3, 0], [-0.5, 0.1, 0]])
    assert len(intersecting_pairs(V, [[0, 1, 2], [3, 4, 5]])) == 1  # one inside the other
    assert len(intersecting_pairs(V, [[0, 1, 2], [6, 7, 8]])) == 1  # edges crossing
    assert len(intersecting_pairs(V, [[0, 1, 2], [9, 10, 11]])) == 0  # apart in the plane
    assert len(intersecting_pairs(V, [[0, 1, 2], [0, 4, 5]])) == 1  # a shared corner, one over the other
    assert len(intersecting_pairs(V, [[0, 1, 2], [0, 6, 8]])) == 0  # a shared corner, side by side
    assert len(intersecting_pairs(V, [[0, 1, 2], [12, 7, 8]])) == 0  # apart across the corner
    V[3:6, 2] = 1e-3
    assert len(intersecting_pairs(V, [[0, 1, 2], [3, 4, 5]])) == 0  # parallel, 1 mm apart


def test_translation_keeps_a_well_separated_result():
    a, b = trimesh.creation.icosphere(3, radius=0.1), trimesh.creation.icosphere(3, radius=0.1)
    c = _box(extents=(0.1, 0.2, 0.3), rotation=_turn(np.random.default_rng(1)))
    V, T, B = _scene(a, b.apply_translation((0.15, 0.05, 0.0)), c.apply_translation((0.0, 0.0, 0.3)))
    pairs = intersecting_pairs(V, T)
    assert len(pairs) > 0 and smallest_distance(V, T, B, 0.01)[0] == 0.0
    assert np.array_equal(intersecting_pairs(V + (1e3, -1e3, 1e3), T), pairs)
    V, T, B = _scene(a, c)
    near = smallest_distance(V, T, B, 0.1)
    assert near[0] > 0.001
    shifted = smallest_distance(V + (1e3, -1e3, 1e3), T, B, 0.1)
    assert abs(shifted[0] - near[0]) < 1e-9  # the pair may differ: a box face's two triangles tie


def test_distance_between_boxes_in_closed_form():
    V, T, B = _scene(_box(), _box(at=(1.003, 0.2, -0.1)))
    assert abs(smallest_distance(V, T, B, 0.01)[0] - 0.003) < 1e-12
    assert smallest_distance(V, T, B, 0.002) == (np.inf, (-1, -1))
    V, T, B = _scene(_box(), _box(at=(0.4, 0.0, 0.0)))
    assert smallest_distance(V, T, B, 0.01)[0] == 0.0
    turn = trimesh.transformations.rotation_matrix
    edge_z = _box(rotation=turn(np.pi / 4, (0, 0, 1)))  # an edge along z at x = √2/2
    edge_y = _box(rotation=turn(np.pi / 4, (0, 1, 0)), at=(2.0, 0.1, 0.05))  # an edge along y at x = 2 - √2/2
    V, T, B = _scene(edge_z, edge_y)
    assert abs(smallest_distance(V, T, B, 1.0)[0] - (2.0 - np.sqrt(2.0))) < 1e-12


def _samples(V, T, per_edge):
    """Points on every triangle at barycentric steps 1/per_edge."""
    u, v = np.meshgrid(np.linspace(0, 1, per_edge + 1), np.linspace(0, 1, per_edge + 1))
    inside = u + v <= 1
    u, v = u[inside], v[inside]
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    return (a[:, None] + u[:, None] * (b - a)[:, None] + v[:, None] * (c - a)[:, None]).reshape(-1, 3)


@pytest.mark.parametrize("seed", range(4))
def test_rotated_distances_within_sampled_bounds(seed):
    rng = np.random.default_rng(seed)
    a = trimesh.creation.icosphere(1, radius=0.3)
    a.apply_transform(_turn(rng))
    b = _box(extents=(0.4, 0.3, 0.5), rotation=_turn(rng), at=rng.normal(size=3) * 0.1 + (0.75, 0, 0))
    V, T, B = _scene(a, b)
    distance, (i, j) = smallest_distance(V, T, B, 1.0)
    assert B[i] != B[j]
    per_edge = 40
    points = [_samples(V, T[B == body], per_edge) for body in (0, 1)]
    sampled = KDTree(points[1]).query(points[0])[0].min()
    spacing = max(np.linalg.norm(V[T] - V[np.roll(T, 1, axis=1)], axis=2).max() / per_edge, 1e-9)
    assert distance <= sampled + 1e-12
    assert sampled - distance <= 2 * spacing


def test_many_spheres_intersect_exactly_where_they_overlap():
    sphere = trimesh.creation.icosphere(4, radius=0.1)
    rng = np.random.default_rng(3)
    grid = [(0.19 * (k % 4), 0.21 * (k // 4), 0.0) for k in range(16)]  # overlapping along x, apart along y
    centers = np.array(grid) + rng.uniform(-0.002, 0.002, (16, 3))
    V, T, B = _scene(*[sphere.copy().apply_translation(c) for c in centers])
    between, within = intersections_by_body(V, T, B)
    found = {tuple(p) for p in np.unique(np.sort(B[between], axis=1), axis=0)}
    gap = np.linalg.norm(centers[:, None] - centers[None], axis=2)
    assert not (np.abs(gap - 0.2) < 0.002).any()  # clear of the facets' error (under 1e-4), either way
    assert found == {(i, j) for i in range(16) for j in range(i + 1, 16) if gap[i, j] < 0.2}
    assert len(within) == 0


def test_bad_input_is_one_sentence():
    with pytest.raises(FrepdInputError, match="vertices"):
        intersecting_pairs(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(FrepdInputError, match="triangles"):
        intersecting_pairs(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(FrepdInputError, match="bodies"):
        smallest_distance(np.zeros((3, 3)), [[0, 1, 2]], [0, 1], 0.1)
    with pytest.raises(FrepdInputError, match="max_distance"):
        smallest_distance(np.zeros((3, 3)), [[0, 1, 2]], [0], np.inf)
    with pytest.raises(FrepdInputError, match="names"):
        first_intersection(np.eye(3), [[0, 1, 2]], [1], ["only one"])
    assert len(intersecting_pairs(np.zeros((0, 3)), np.zeros((0, 3), int))) == 0
