"""Face input: loader validation, signed distance and ray casts against brute-force NumPy references.

The references here are independent of the Warp code: the closest point on every triangle by
Ericson's Voronoi-region method (Real-Time Collision Detection, 5.1.5), vectorised over triangles in
float64, and the angle-weighted pseudo-normal of the closest feature built from an edge dictionary.

Tolerances: unsigned distance 1e-4 mm (Warp works in float32 on coordinates of ~100 mm, whose
rounding is ~1e-5 mm); the sign is compared wherever the point is more than 1e-3 mm from the skin
and every triangle within 1e-4 mm of the closest distance gives the same sign (points on the medial
axis of two skin sheets, e.g. inside the lips, have no well-defined closest feature).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh
import warp as wp
from conftest import devices

from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import (
    FaceInputError,
    FaceInputWarning,
    FaceMesh,
    face_from_arrays,
    load_face,
)
from warpmask.kernels import face_distance

# Region codes of the brute-force closest point: 0..2 vertex k, 3..5 edge e, 6 interior.
VERTEX, EDGE, INTERIOR = 0, 3, 6


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point of ``p`` (3,) on each triangle (a, b, c) (T, 3): points (T, 3), region (T,)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        out = a + ab * (vb * denom)[:, None] + ac * (vc * denom)[:, None]
        region = np.full(len(a), INTERIOR)
        # Later assignments have lower priority, so go from the last Ericson test to the first.
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)  # edge 1 = (b, c)
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        out[m] = (b + (c - b) * w[:, None])[m]
        region[m] = EDGE + 1
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)  # edge 2 = (c, a)
        w = d2 / (d2 - d6)
        out[m] = (a + ac * w[:, None])[m]
        region[m] = EDGE + 2
        m = (d6 >= 0) & (d5 <= d6)  # vertex c
        out[m], region[m] = c[m], VERTEX + 2
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)  # edge 0 = (a, b)
        v = d1 / (d1 - d3)
        out[m] = (a + ab * v[:, None])[m]
        region[m] = EDGE + 0
        m = (d3 >= 0) & (d4 <= d3)  # vertex b
        out[m], region[m] = b[m], VERTEX + 1
        m = (d1 <= 0) & (d2 <= 0)  # vertex a
        out[m], region[m] = a[m], VERTEX + 0
    return out, region


class BruteForce:
    """Float64 reference: closest feature, its pseudo-normal and whether it lies on the rim."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray) -> None:
        self.v = np.asarray(vertices, np.float64)
        self.t = np.asarray(triangles)
        a, b, c = (self.v[self.t[:, k]] for k in range(3))
        self.abc = a, b, c
        n = np.cross(b - a, c - a)
        self.fn = n / np.linalg.norm(n, axis=1, keepdims=True)
        # vertex pseudo-normals: sum of angle * face normal
        self.vn = np.zeros_like(self.v)
        corners = (a, b, c)
        for k in range(3):
            e1 = corners[(k + 1) % 3] - corners[k]
            e2 = corners[(k + 2) % 3] - corners[k]
            cosang = (e1 * e2).sum(1) / np.linalg.norm(e1, axis=1) / np.linalg.norm(e2, axis=1)
            ang = np.arccos(np.clip(cosang, -1, 1))
            for i, tri in enumerate(self.t[:, k]):
                self.vn[tri] += ang[i] * self.fn[i]
        # edge dictionary: undirected edge -> triangles using it
        self.edge_tris: dict[tuple[int, int], list[int]] = {}
        for i, tri in enumerate(self.t):
            for e in range(3):
                key = tuple(sorted((int(tri[e]), int(tri[(e + 1) % 3]))))
                self.edge_tris.setdefault(key, []).append(i)
        self.boundary_vertex = np.zeros(len(self.v), bool)
        for (i, j), tris in self.edge_tris.items():
            if len(tris) == 1:
                self.boundary_vertex[[i, j]] = True

    def feature(self, tri: int, region: int) -> tuple[np.ndarray, bool]:
        """Pseudo-normal and rim flag of a closest feature."""
        t = self.t[tri]
        if region == INTERIOR:
            return self.fn[tri], False
        if region < EDGE:
            k = int(t[region])
            return self.vn[k], bool(self.boundary_vertex[k])
        e = region - EDGE
        tris = self.edge_tris[tuple(sorted((int(t[e]), int(t[(e + 1) % 3]))))]
        return self.fn[tris].sum(0), len(tris) == 1

    def query(self, p: np.ndarray):
        """Distance, closest point, sign and rim flag of ``p``.

        Closest point, sign (+1/-1) and rim flag are None when triangles within 1e-4 mm of the
        closest distance disagree about them (distinct points more than 1e-3 mm apart).
        """
        pts, region = closest_on_triangles(p, *self.abc)
        dist = np.linalg.norm(pts - p, axis=1)
        best = int(np.argmin(dist))
        near = np.flatnonzero(dist <= dist[best] + 1e-4)
        signs, rims = set(), set()
        for i in near:
            normal, rim = self.feature(int(i), int(region[i]))
            rims.add(rim)
            signs.add(1.0 if rim or normal @ (p - pts[i]) >= 0 else -1.0)
        unique = np.linalg.norm(pts[near] - pts[best], axis=1).max() <= 1e-3
        sign = signs.pop() if len(signs) == 1 else None
        rim = rims.pop() if len(rims) == 1 else None
        return dist[best], pts[best] if unique else None, sign, rim


def _crop(face: FaceMesh, lo, hi) -> FaceMesh:
    """Triangles with all vertices inside the box [lo, hi] [mm] (unused vertices are kept)."""
    inside = ((face.vertices >= lo) & (face.vertices <= hi)).all(axis=1)
    tris = face.triangles[inside[face.triangles].all(axis=1)]
    return FaceMesh(vertices=face.vertices, triangles=tris, name=face.name + "_crop")


@pytest.fixture(scope="module")
def ict_crop(faces_dir) -> FaceMesh:
    """Nose/mouth region of the ICT mean face: its cut edges are a rim, the mouth slit a hole."""
    return _crop(load_face(faces_dir / "ict_mean_neutral.ply"), [-45.0, -75.0, -60.0], [45.0, 45.0, 1.0])


@pytest.mark.parametrize("device", devices())
def test_signed_distance_matches_brute_force(ict_crop, device):
    face = ict_crop
    ref = BruteForce(face.vertices, face.triangles)
    rng = np.random.default_rng(7)
    # 500 points within +-15 mm of the skin in front of the nose and mouth ...
    front = face.vertices[(np.abs(face.vertices[:, 0]) < 35) & (face.vertices[:, 1] > -65) & (face.vertices[:, 1] < 35)]
    base = front[rng.integers(len(front), size=500)]
    pts = base + rng.normal(size=(500, 3)) * np.array([2.0, 2.0, 7.0])
    pts[:, 2] = base[:, 2] + rng.uniform(-15, 15, 500)
    # ... plus 100 points within 4 mm of rim vertices (outer cut and mouth slit)
    rim_v = face.vertices[face.boundary_vertices]
    pts = np.vstack([pts, rim_v[rng.integers(len(rim_v), size=100)] + rng.uniform(-4, 4, (100, 3))])

    phi, closest, rim = FaceQuery(face, device).signed_distance(pts)

    compared_sign = compared_rim = compared_point = 0
    for i, p in enumerate(pts):
        dist, cp, sign, ref_rim = ref.query(p)
        assert abs(abs(phi[i]) - dist) <= 1e-4, (i, phi[i], dist)
        assert np.linalg.norm(closest[i] - p) == pytest.approx(dist, abs=1e-4)
        if cp is not None:
            assert np.linalg.norm(closest[i] - cp) <= 1e-3, (i, closest[i], cp)
            compared_point += 1
        if sign is not None and dist > 1e-3:
            assert np.sign(phi[i]) == sign, (i, p, phi[i], sign)
            compared_sign += 1
        if ref_rim is not None:
            assert rim[i] == ref_rim, (i, p)
            compared_rim += 1
    assert compared_sign >= 580 and compared_rim >= 590 and compared_point >= 570
    assert rim.sum() >= 20 and (phi < 0).sum() >= 100 and (phi > 0).sum() >= 100


def _distance_to_rim(face: FaceMesh, x: np.ndarray) -> float:
    """Distance [mm] from ``x`` (3,) to the nearest boundary edge of ``face``."""
    a, b = face.vertices[face.boundary_edges[:, 0]], face.vertices[face.boundary_edges[:, 1]]
    t = np.clip(np.einsum("ij,ij->i", x - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * (b - a) - x, axis=1).min())


def test_point_beyond_cut_rim_is_flagged(ict_crop):
    face = ict_crop
    # A point 6 mm outside the cut at the right cheek (the crop ends at x = -45 mm).
    v = face.vertices
    rim_idx = np.flatnonzero(face.boundary_vertices & (v[:, 0] < -40) & (np.abs(v[:, 1] + 10) < 10))
    p = v[rim_idx[0]] + np.array([-6.0, 0.0, 0.0])
    dist, cp, _, ref_rim = BruteForce(face.vertices, face.triangles).query(p)
    assert ref_rim is True
    phi, closest, rim = FaceQuery(face, "cpu").signed_distance(p[None])
    assert rim[0]
    assert phi[0] == pytest.approx(dist, abs=1e-4) and phi[0] > 0
    np.testing.assert_allclose(closest[0], cp, atol=1e-4)
    assert _distance_to_rim(face, closest[0]) < 1e-4


def _beyond_rim_edge(face: FaceMesh, edge: np.ndarray, step: float) -> np.ndarray:
    """A point ``step`` [mm] beyond the middle of a boundary edge, in its triangle's plane."""
    i, j = edge
    tri = face.triangles[np.flatnonzero((face.triangles == i).any(1) & (face.triangles == j).any(1))[0]]
    k = next(int(x) for x in tri if x not in (i, j))
    a, b, c = face.vertices[[i, j, k]]
    mid = (a + b) / 2
    along = (b - a) / np.linalg.norm(b - a)
    out = mid - c
    out -= (out @ along) * along
    return mid + step * out / np.linalg.norm(out)


def test_point_over_open_mouth_is_flagged(faces_dir):
    face = load_face(faces_dir / "ict_id02_jawopen100.ply")
    # The mouth hole: the 74-vertex boundary loop, y in -79..-36 mm; take its midline edges.
    e = face.boundary_edges
    mid = face.vertices[e].mean(axis=1)
    mouth = (np.abs(mid[:, 0]) < 4) & (mid[:, 1] < -30) & (mid[:, 1] > -85) & (mid[:, 2] > -60)
    assert mouth.sum() >= 2
    ref = BruteForce(face.vertices, face.triangles)
    q = FaceQuery(face, "cpu")
    for edge in e[mouth]:  # upper and lower lip edges of the opening
        p = _beyond_rim_edge(face, edge, 3.0)
        dist, cp, _, ref_rim = ref.query(p)
        assert ref_rim is True and dist == pytest.approx(3.0, abs=1e-6)
        phi, closest, rim = q.signed_distance(p[None])
        assert rim[0] and phi[0] == pytest.approx(dist, abs=1e-4) and phi[0] > 0
        np.testing.assert_allclose(closest[0], cp, atol=1e-4)
        assert _distance_to_rim(face, closest[0]) < 1e-4


def test_signed_distance_beyond_max_dist(ict_crop):
    q = FaceQuery(ict_crop, "cpu")
    p = np.array([[0.0, 0.0, 50.0]])
    phi, closest, rim = q.signed_distance(p, max_dist=10.0)
    assert phi[0] == pytest.approx(10.0) and not rim[0]
    np.testing.assert_allclose(closest[0], p[0], atol=1e-5)


def test_device_func_gives_contact_normal(ict_crop):
    """face_signed_distance inside a user kernel: normal is the unit direction to the point."""

    @wp.kernel
    def normals(
        # Inputs:
        field: face_distance.FaceField,
        points: wp.array(dtype=wp.vec3),
        # Outputs:
        out: wp.array(dtype=wp.vec3),
    ):
        tid = wp.tid()
        out[tid] = face_distance.face_signed_distance(field, points[tid], 100.0).normal

    q = FaceQuery(ict_crop, "cpu")
    pts = np.array([[0.0, 0.0, 5.0], [0.0, -20.0, 0.0], [10.0, 10.0, -30.0]])
    out = wp.empty(3, dtype=wp.vec3, device="cpu")
    wp.launch(normals, dim=3, inputs=[q.field, wp.array(pts, dtype=wp.vec3, device="cpu")], outputs=[out], device="cpu")
    phi, closest, _ = q.signed_distance(pts)
    expected = (pts - closest) / phi[:, None]
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-5)


@wp.kernel
def _phi_kernel(
    # Inputs:
    field: face_distance.FaceField,
    points: wp.array(dtype=wp.vec3),
    # Outputs:
    phi: wp.array(dtype=float),
):
    tid = wp.tid()
    phi[tid] = face_distance.face_signed_distance(field, points[tid], 100.0).phi


def test_phi_gradient_is_the_contact_normal(ict_crop):
    """Warp's autodiff through face_signed_distance: d phi / d x is the unit contact normal."""
    q = FaceQuery(ict_crop, "cpu")
    pts = np.array([[0.0, 0.0, 5.0], [0.0, -20.0, -5.0], [10.0, 10.0, -30.0], [30.0, 0.0, -10.0]])
    x = wp.array(pts, dtype=wp.vec3, device="cpu", requires_grad=True)
    phi = wp.zeros(len(pts), dtype=float, device="cpu", requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(_phi_kernel, dim=len(pts), inputs=[q.field, x], outputs=[phi], device="cpu")
    tape.backward(grads={phi: wp.ones(len(pts), dtype=float, device="cpu")})
    ref_phi, closest, _ = q.signed_distance(pts)
    assert (ref_phi < 0).any() and (ref_phi > 0).any()
    np.testing.assert_allclose(x.grad.numpy(), (pts - closest) / ref_phi[:, None], atol=1e-4)


def moller_trumbore(o: np.ndarray, d: np.ndarray, v: np.ndarray, t: np.ndarray) -> float:
    """Nearest ray parameter of ray o + s d against all triangles (inf for a miss)."""
    a, b, c = (v[t[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = (e1 * h).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o - a
        u = (s * h).sum(1) * inv
        q = np.cross(s, e1)
        w = (q @ d) * inv
        tt = (e2 * q).sum(1) * inv
    ok = (np.abs(det) > 1e-12) & (u >= 0) & (w >= 0) & (u + w <= 1) & (tt > 0)
    return float(tt[ok].min()) if ok.any() else np.inf


def test_raycast_matches_brute_force(faces_dir):
    face = load_face(faces_dir / "ict_id02_jawopen100.ply")
    rng = np.random.default_rng(3)
    origins = np.column_stack([rng.uniform(-40, 40, 200), rng.uniform(-90, 50, 200), np.full(200, 50.0)])
    hit, points, t = FaceQuery(face, "cpu").raycast(origins, np.array([0.0, 0.0, -1.0]), 400.0)
    misses = 0
    for i, o in enumerate(origins):
        ref = moller_trumbore(o, np.array([0.0, 0.0, -1.0]), face.vertices, face.triangles)
        if np.isfinite(ref):
            assert hit[i] and t[i] == pytest.approx(ref, abs=1e-3)
            np.testing.assert_allclose(points[i], o + [0, 0, -ref], atol=1e-3)
        else:
            assert not hit[i] and t[i] == 400.0
            misses += 1
    assert misses >= 5  # rays through the open mouth hit nothing


# -- loader errors -------------------------------------------------------------------------------
def _write(tmp_path, name: str, vertices, faces) -> str:
    path = tmp_path / name
    trimesh.Trimesh(vertices=vertices, faces=faces, process=False).export(path)
    return path


def test_missing_file(tmp_path):
    path = tmp_path / "nope.ply"
    with pytest.raises(FaceInputError, match=r"nope\.ply: file not found; check the path"):
        load_face(path)


def test_unreadable_file(tmp_path):
    path = tmp_path / "garbage.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nend_header\n\x00\x01")
    with pytest.raises(FaceInputError, match=r"garbage\.ply: cannot be read as a triangle mesh .*; re-export it as"):
        load_face(path)


def test_nan_vertex(tmp_path, faces_dir):
    m = trimesh.load(faces_dir / "niosh_medium_face.ply", process=False)
    v = np.array(m.vertices)
    v[[17, 40]] = np.nan
    path = _write(tmp_path, "nan_face.ply", v, m.faces)
    message = r"nan_face\.ply: 2 vertices are NaN or infinite \(first: vertex 17\); remove or repair"
    with pytest.raises(FaceInputError, match=message):
        load_face(path)


def test_metres_instead_of_mm(tmp_path, faces_dir):
    m = trimesh.load(faces_dir / "niosh_medium_face.ply", process=False)
    path = _write(tmp_path, "face_in_m.ply", np.array(m.vertices) * 0.001, m.faces)
    original = load_face(faces_dir / "niosh_medium_face.ply")
    assert original.scale == 1.0 and original.unit_note is None
    found = load_face(path)  # no scale given: the size says metres
    assert found.scale == 1000.0 and found.diagonal == pytest.approx(original.diagonal)
    assert re.search(r"face_in_m\.ply: a bounding-box diagonal of 0\.\d+ says the scan is in metres", found.unit_note)
    message = r"face_in_m\.ply: .*looks like metres: scale by 1000 \(scale = 1000 in the scene\)"
    with pytest.raises(FaceInputError, match=message):
        load_face(path, scale=1.0)  # a scale that is given is obeyed, and checked
    assert load_face(path, scale=1000.0).diagonal == pytest.approx(original.diagonal)


def test_units_found_from_the_size_and_sizes_that_tell_none():
    v, t = _grid(100.0)
    cm = face_from_arrays(v / 5.0, t, name="cm", scale=None)  # a 28 cm diagonal
    assert cm.scale == 10.0 and "in centimetres: scaled by 10" in cm.unit_note
    np.testing.assert_allclose(cm.vertices, 2.0 * v)
    with pytest.raises(FaceInputError, match=r"centimetres or in inches\? set \[face\] scale = 10 or 25\.4"):
        face_from_arrays(v / 10.0, t, name="cm or in", scale=None)  # 14 cm or 14 in
    with pytest.raises(FaceInputError, match=r"which is a face \(80-800 mm\) in no unit"):
        face_from_arrays(v * 100.0, t, name="huge", scale=None)


def test_centimetres_and_implausible_sizes():
    v, t = _grid(100.0)
    with pytest.raises(FaceInputError, match=r"<arrays>: .*looks like centimetres: scale by 10"):
        face_from_arrays(v / 10.0, t, name="cm")
    with pytest.raises(FaceInputError, match=r"<arrays>: bounding-box diagonal is .* give the scan in millimetres"):
        face_from_arrays(v * 100.0, t, name="huge")


def test_empty_mesh(tmp_path):
    path = tmp_path / "empty.obj"
    path.write_text("# nothing here\n")
    with pytest.raises(FaceInputError, match=r"empty\.obj: empty mesh \(0 vertices, 0 triangles\); export"):
        load_face(path)
    with pytest.raises(FaceInputError, match=r"<arrays>: empty mesh \(0 vertices, 0 triangles\); export"):
        face_from_arrays(np.zeros((0, 3)), np.zeros((0, 3), int), name="empty")


def test_not_triangles_and_bad_indices():
    v, t = _grid(100.0)
    with pytest.raises(FaceInputError, match=r"<arrays>: faces must be triangles.*triangulate"):
        face_from_arrays(v, np.hstack([t, t[:, :1]]), name="quads")
    with pytest.raises(FaceInputError, match=r"<arrays>: triangle indices must lie in \[0, \d+\].*re-export"):
        face_from_arrays(v, t + 5, name="shifted")


def _grid(size: float, n: int = 20):
    """A curved square patch of side ``size`` [mm]: vertices (n*n, 3), triangles (2(n-1)^2, 3)."""
    x, y = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    v = np.column_stack([x.ravel(), y.ravel(), -(x.ravel() ** 2 + y.ravel() ** 2) / (4 * size)])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def test_degenerate_mesh(tmp_path):
    v, t = _grid(100.0)
    flat = t.copy()
    flat[:, 2] = flat[:, 1]  # every triangle has a repeated vertex: zero area
    path = _write(tmp_path, "flat.obj", v, flat)
    with pytest.raises(FaceInputError, match=r"flat\.obj: \d+ of \d+ triangles \(100 %\) are degenerate.*remesh"):
        load_face(path)


def test_few_degenerate_triangles_are_dropped_with_warning():
    v, t = _grid(100.0)
    extra = np.array([[0, 1, 1], [5, 5, 5]])  # zero area, opening no crack
    with pytest.warns(FaceInputWarning, match=r"<arrays>: 2 of \d+ triangles .* degenerate.*dropped"):
        face = face_from_arrays(v, np.vstack([t, extra]), name="grid")
    np.testing.assert_array_equal(face.triangles, t)


def test_degenerate_sliver_inside_surface_is_error():
    # A vertex in the middle of an interior edge a-c, with a zero-area sliver (a, n, c) along it.
    v, t = _grid(100.0)
    n = len(v)
    mid = (v[t[0, 0]] + v[t[0, 2]]) / 2  # midpoint of the diagonal a-c shared by two triangles
    v = np.vstack([v, mid])
    a, b, c = t[0]
    rest = t[1:]
    tris = np.vstack([rest, [[a, b, n], [n, b, c], [a, n, c]]])  # (a, n, c) has zero area
    with pytest.raises(FaceInputError, match=r"<arrays>: 1 of .* degenerate.*would open \d+ cracks"):
        face_from_arrays(v, tris, name="sliver")


def test_rim_flags_and_boundary_of_a_patch():
    v, t = _grid(100.0, n=5)
    face = face_from_arrays(v, t, name="patch")
    # a 5x5 grid has 16 boundary edges and 16 boundary vertices
    assert len(face.boundary_edges) == 16 and face.boundary_vertices.sum() == 16
    bits = face.rim_flags
    for tri, b in zip(face.triangles, bits):
        for e in range(3):
            i, j = v[tri[e]], v[tri[(e + 1) % 3]]
            on_border = any(np.isclose(i[k], j[k]) and np.isclose(abs(i[k]), 50.0) for k in (0, 1))
            assert bool(b >> e & 1) == on_border
    moved = face.translated([1.0, 2.0, 3.0]).scaled(2.0)
    np.testing.assert_allclose(moved.bounds, (face.bounds + [1.0, 2.0, 3.0]) * 2.0)


def test_a_scan_s_rims_are_its_edge_and_its_holes_and_a_hole_under_the_cushion_is_named():
    from warpmask.commands.placement import UNDER_CUSHION_MM, missing_skin_note

    v, t = _grid(100.0, n=41)  # 2.5 mm spacing
    centre = np.array([20.0, -10.0])
    inside = np.linalg.norm(v[:, :2] - centre, axis=1) < 6.0  # a hole of about 12 mm across
    keep = ~inside[t].any(axis=1)
    face = face_from_arrays(v, t[keep], name="holed")
    rims = face.rims
    assert len(rims) == 2
    i = np.arange(41 * 41).reshape(41, 41)
    border = np.concatenate([i[0, :], i[1:, -1], i[-1, -2::-1], i[-2:0:-1, 0], i[:1, 0]])
    outer = np.linalg.norm(np.diff(v[border], axis=0), axis=1).sum()  # the square's edge, over the bowl
    assert rims[0].length == pytest.approx(outer, rel=1e-12)  # the outer edge, first
    # Every triangle touching a vertex within 6 mm is gone: the rim lies 6 mm to a cell's diagonal out.
    reach = 6.0 + 2.5 * np.sqrt(2.0)
    hole = v[rims[1].vertices]
    assert np.all(np.linalg.norm(hole[:, :2] - centre, axis=1) <= reach + 1e-9)
    assert 12.0 <= rims[1].extent <= 2 * reach

    # A cushion's rest shell: a ring of nodes (15 mm radius) just above the skin.
    ring = np.linspace(0.0, 2 * np.pi, 200)

    def shell(x0):
        xy = np.column_stack([x0 + 15.0 * np.cos(ring), -10.0 + 15.0 * np.sin(ring)])
        z = -(xy**2).sum(axis=1) / 400.0 + 0.5 * UNDER_CUSHION_MM
        return np.column_stack([xy, z])

    assert missing_skin_note(face, shell(-20.0)) is None  # 15 mm off the hole and off the edge
    note = missing_skin_note(face, shell(5.0))  # the ring runs over the hole's middle
    assert note.startswith("holed: the scan ends under the cushion: a hole about 1") and "fill the hole" in note
    assert "its edge" not in note
    assert "its edge" in missing_skin_note(face, shell(-40.0))  # past the scan's side
