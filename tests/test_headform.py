"""The synthetic headform: a valid open surface, calibrated on the NIOSH headforms, smooth.

Dimensions are measured the same way on the headform and on the NIOSH meshes (landmarks from
``detect_landmarks``; for NIOSH the menton of ``landmarks.json``, for the headform its lower rim):
they must agree within 10 % for MEDIUM and LARGE.  The depth of the front of the face must agree
within 1.5 mm RMS (MEDIUM; measured 1.1) and 2.0 mm RMS (LARGE; measured 1.5).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from warpmask.face.distance import FaceQuery
from warpmask.face.headform import HeadformSize, make_headform
from warpmask.face.landmarks import detect_landmarks
from warpmask.face.mesh import FaceMesh, face_from_arrays, load_face

SIZES = list(HeadformSize)
# Design heights [mm] of the landmarks (sellion, subnasale, stomion, pogonion) of each size.
DESIGN = {
    HeadformSize.SMALL: (35.0, -14.8, -33.5, -61.5),
    HeadformSize.MEDIUM: (37.1, -15.7, -38.0, -68.7),
    HeadformSize.LARGE: (39.2, -13.9, -42.5, -75.9),
}


@pytest.fixture(scope="module")
def headforms() -> dict[HeadformSize, FaceMesh]:
    return {size: make_headform(size) for size in SIZES}


def _boundary_loops(face: FaceMesh) -> int:
    """Number of connected components of the boundary edges."""
    edges = face.boundary_edges
    parent = {int(v): int(v) for v in np.unique(edges)}

    def root(v: int) -> int:
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    for a, b in edges:
        parent[root(int(a))] = root(int(b))
    return len({root(v) for v in parent})


@pytest.mark.parametrize("size", SIZES)
def test_valid_open_surface(headforms, size):
    face = headforms[size]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no degenerate triangle to drop
        face_from_arrays(face.vertices, face.triangles, name=face.name)
    v = face.vertices[face.triangles]
    quality = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1) / (face.edge_lengths**2).sum(1)
    assert quality.min() > 0.05  # 0.29 is equilateral
    assert _boundary_loops(face) == 1
    # A height field whose triangles all face +Z in projection cannot fold over or self-intersect.
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    area_xy = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert (area_xy > 0).all() and (face.face_normals[:, 2] > 0).all()
    edges = np.sort(np.stack([face.triangles, np.roll(face.triangles, -1, 1)], 2).reshape(-1, 2), 1)
    assert np.unique(edges, axis=0, return_counts=True)[1].max() == 2  # manifold


@pytest.mark.parametrize("size", SIZES)
def test_nose_tip_at_origin_and_normals_out(headforms, size):
    face = headforms[size]
    tip = np.flatnonzero((face.vertices == 0.0).all(axis=1))
    assert len(tip) == 1
    z = face.vertices[:, 2]
    assert z[tip[0]] == 0.0 and np.sort(z)[-2] < 0.0  # the one most forward vertex
    assert face.vertex_pseudo_normals[tip[0]] @ [0.0, 0.0, 1.0] > 0.99
    near = np.linalg.norm(face.vertices, axis=1) < 8.0
    assert (face.vertex_pseudo_normals[near, 2] > 0.5).all()


@pytest.mark.parametrize("resolution", [1.5, 2.0, 3.5])
def test_median_edge_is_the_resolution(resolution):
    face = make_headform(HeadformSize.MEDIUM, resolution_mm=resolution)
    assert np.median(face.edge_lengths) == pytest.approx(resolution, rel=0.05)


def test_bad_arguments():
    with pytest.raises(TypeError, match="HeadformSize"):
        make_headform("medium")
    with pytest.raises(ValueError, match=r"resolution_mm must be in \[0.5, 10\] mm"):
        make_headform(resolution_mm=0.1)


def _dims(face: FaceMesh, menton_y: float | None = None) -> dict[str, float]:
    """Face dimensions [mm] from detected landmarks (see the module docstring)."""
    lm = detect_landmarks(face)
    v = face.vertices
    menton = v[:, 1].min() if menton_y is None else menton_y
    front = (v[:, 1] >= lm.subnasale[1]) & (v[:, 1] <= lm.sellion[1]) & (v[:, 2] >= -60.0)
    y_alae = 0.5 * (lm.subnasale[1] + lm.nose_tip[1])
    x = np.arange(-40.0, 40.001, 0.25)
    origins = np.column_stack([x, np.full_like(x, y_alae), np.full_like(x, 50.0)])
    _, hits, _ = FaceQuery(face, "cpu").raycast(origins, [0.0, 0.0, -1.0], 300.0)
    cheek = np.interp([-25.0, 25.0], x, hits[:, 2]).mean()
    nose = x[hits[:, 2] > cheek + 3.0]
    return {
        "face length": lm.sellion[1] - menton,
        "face width": float(np.ptp(v[front, 0])),
        "nose protrusion": lm.nose_tip[2] - lm.subnasale[2],
        "nose breadth": float(np.ptp(nose)),
        "nasal height": lm.sellion[1] - lm.subnasale[1],
        "mouth width": lm.mouth_left[0] - lm.mouth_right[0],
        "subnasale-pogonion": lm.subnasale[1] - lm.pogonion[1],
    }


NIOSH = [(HeadformSize.MEDIUM, "niosh_medium_face"), (HeadformSize.LARGE, "niosh_large_face")]


@pytest.mark.parametrize("size, niosh", NIOSH)
def test_dimensions_match_niosh(headforms, faces_dir, size, niosh):
    ref_face = load_face(faces_dir / f"{niosh}.ply")
    gt = json.loads((faces_dir / "landmarks.json").read_text())["files"][niosh]["landmarks"]
    ref = _dims(ref_face, gt["menton_chin_bottom"][1])
    ref["mouth width"] = gt["mouth_corner_left"][0] - gt["mouth_corner_right"][0]
    ours = _dims(headforms[size])
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, rel=0.10), (key, ours[key], value)


@pytest.mark.parametrize("size, niosh", NIOSH)
def test_shape_matches_niosh(headforms, faces_dir, size, niosh):
    """Depth of the front of the face (|x| <= 52 mm, chin to forehead) seen from the front."""
    x, y = np.meshgrid(np.arange(-52.0, 52.1, 4.0), np.arange(-78.0, 60.1, 4.0))
    origins = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 50.0)])
    depth = []
    for face in (load_face(faces_dir / f"{niosh}.ply"), headforms[size]):
        hit, points, _ = FaceQuery(face, "cpu").raycast(origins, [0.0, 0.0, -1.0], 300.0)
        depth.append(np.where(hit, points[:, 2], np.nan))
    diff = depth[1] - depth[0]
    both = np.isfinite(diff)
    assert both.mean() > 0.85
    assert np.sqrt(np.mean(diff[both] ** 2)) <= {HeadformSize.MEDIUM: 1.5, HeadformSize.LARGE: 2.0}[size]


def test_sizes_are_ordered(headforms):
    dims = [_dims(headforms[s]) for s in (HeadformSize.SMALL, HeadformSize.MEDIUM, HeadformSize.LARGE)]
    for key in ("face length", "face width", "nose breadth", "mouth width"):
        assert dims[0][key] < dims[1][key] < dims[2][key], key


@pytest.mark.parametrize("size", SIZES)
def test_landmarks_detected_at_design_heights(headforms, size):
    lm = detect_landmarks(headforms[size])
    sellion, subnasale, stomion, pogonion = DESIGN[size]
    np.testing.assert_array_equal(lm.nose_tip, 0.0)
    assert lm.sellion[1] == pytest.approx(sellion, abs=2.5)
    assert lm.subnasale[1] == pytest.approx(subnasale, abs=2.5)
    assert lm.pogonion[1] == pytest.approx(pogonion, abs=2.5)
    for corner in (lm.mouth_right, lm.mouth_left):
        assert corner[1] == pytest.approx(stomion, abs=2.0)
    for point in (lm.sellion, lm.subnasale, lm.pogonion):
        assert point[0] == 0.0


def _max_dihedral_deg(face: FaceMesh) -> float:
    """Largest angle between the normals of two triangles sharing an edge [deg]."""
    t = face.triangles
    keys = np.sort(np.stack([t, np.roll(t, -1, 1)], 2).reshape(-1, 2), 1)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    tri = np.repeat(np.arange(len(t)), 3)[order]
    shared = np.flatnonzero(inverse[order][1:] == inverse[order][:-1])
    n = face.face_normals
    cos = np.einsum("ij,ij->i", n[tri[shared]], n[tri[shared + 1]])
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())


def test_smooth_without_creases():
    """C1 surface: the sharpest fold between neighbouring triangles shrinks with the edge length.

    A crease would keep its angle however fine the mesh; measured 21.6 deg at 1 mm, 14.1 at 0.5 mm.
    """
    coarse = _max_dihedral_deg(make_headform(HeadformSize.MEDIUM, resolution_mm=1.0))
    fine = _max_dihedral_deg(make_headform(HeadformSize.MEDIUM, resolution_mm=0.5))
    assert coarse < 30.0
    assert fine < 0.75 * coarse
