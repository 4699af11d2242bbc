"""Reader of the paper code's data (warpmask.io.maskdesign): formats, the generic and initial custom designs.

Tests that need the data use the ``maskdesign_dir`` fixture (skipped when the folder is absent);
the data is GPL and only read, never copied into the project.
"""

from __future__ import annotations

import numpy as np
import pytest
from distance_reference import near_triangles, unsigned_distance

from warpmask.face.distance import FaceQuery
from warpmask.geometry.bspline import PeriodicKnots
from warpmask.geometry.cushion import ProfileParam, profile_points
from warpmask.geometry.sweep import ShellResolution, SweptSurface
from warpmask.geometry.tetmesh import build_topology, checked_topology, tet_volumes
from warpmask.io import maskdesign as md

# -- helpers ---------------------------------------------------------------------------------------


def _deboor(y: np.ndarray, c: np.ndarray, u: float, span: int, der: int = 0, p: int = 3) -> np.ndarray:
    """Independent B-spline evaluation on the full knot vector y (the paper code's layout).

    Control points c_{span-p..span} are active on [y_span, y_span+1); a derivative is the
    degree p-1 spline of the differenced control points on y[1:-1].
    """
    if der:
        q = np.array([p * (c[i + 1] - c[i]) / (y[i + p + 1] - y[i + 1]) for i in range(len(c) - 1)])
        return _deboor(y[1:-1], q, u, span - 1, der - 1, p - 1)
    d = [np.asarray(c[span - p + j], dtype=np.float64) for j in range(p + 1)]
    for r in range(1, p + 1):
        for j in range(p, r - 1, -1):
            i = span - p + j
            a = (u - y[i]) / (y[i + p + 1 - r] - y[i])
            d[j] = (1 - a) * d[j - 1] + a * d[j]
    return d[p]


def _raw_rail(path):
    toks = path.read_text().split()
    y = np.array(toks[toks.index("all_knots_:") + 1 : toks.index("all_knots_:") + 29], float)
    c = np.array(toks[toks.index("control_points_:") + 1 :], float).reshape(-1, 3)
    return y, c


def _signed_area_xy(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _rail_text(knots: np.ndarray, cp: np.ndarray, *, all_knots=None, wrap=None) -> str:
    k = len(knots)
    y = PeriodicKnots(knots).extended() if all_knots is None else all_knots
    rows = np.vstack([cp, cp[:4] if wrap is None else wrap])
    lines = [
        "domain_: 0 1", "degree_: 3", "order_: 4", f"dim_space_: {k}", "is_periodic_: 1",
        f"number_of_all_knots_: {k + 8}", "all_knots_: " + " ".join(f"{v:.6g}" for v in y) + " ", "dim_point_: 3",
        "control_points_: " + "\n".join(" ".join(f"{v:.6g}" for v in row) for row in rows),
    ]  # fmt: skip
    return "\n".join(lines) + "\n"


def _circle_rail(k: int = 8):
    a = -2 * np.pi * np.arange(k) / k
    return np.arange(k) / k + 0.01, np.stack([40 * np.sin(a), 50 * np.cos(a), np.zeros(k)], axis=1)


def _rim_distance_rows(design, n_t, boundary):
    res = ShellResolution(n_u=11, n_t=n_t, n_h=2)
    nodes, _, sweeps = SweptSurface.for_design(design, res, "cpu").evaluate_design(design)
    rim = nodes.reshape(res.n_h, res.n_t, res.n_u, 3)[0, :, 0]
    return md.polyline_distance(rim, boundary), sweeps


def _checked_volumes(design) -> np.ndarray:
    res = ShellResolution()
    nodes, _, _ = SweptSurface.for_design(design, res, "cpu").evaluate_design(design)
    topo = checked_topology(nodes, build_topology(res), name=design.name)  # raises on inverted tets
    return tet_volumes(nodes, topo.tets)


# -- fixtures --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def data(maskdesign_dir):
    return md.MaskdesignData.from_root(maskdesign_dir)


@pytest.fixture(scope="module")
def boundary(data):
    return md.read_boundary(data.outside_boundary)


@pytest.fixture(scope="module")
def generic(data):
    return md.generic_cushion(data)


@pytest.fixture(scope="module")
def face_query(data):
    from warpmask.face.mesh import load_face

    return FaceQuery(load_face(data.face), "cpu")


@pytest.fixture(scope="module")
def custom(data, face_query, generic):
    return md.fit_initial_custom(data, face_query, generic=generic)


# -- the rail --------------------------------------------------------------------------------------


def test_rail_matches_readme_check_values(data):
    knots, cp = md.read_rail(data.rail)
    assert knots.count == 20 and cp.shape == (20, 3)
    # README values, to their printed precision (2 decimals for r(0), 1 decimal for the others).
    checks = [(0.0, (-4.53, 54.49, 3.24), 0.006), (0.25, (36.5, 7.5, -9.5), 0.06),
              (0.5, (9.8, -37.9, 0.5), 0.06), (0.75, (-39.6, -1.6, -14.6), 0.06)]  # fmt: skip
    for t, ref, tol in checks:
        assert np.abs(knots.evaluate(cp, [t])[0] - ref).max() < tol, t
    # The paper code's own evaluation (de Boor on the file's padded knot vector and 24 control rows).
    # The file prints knots to 6 digits, so its padding y_0..y_3, y_24..y_27 differs from the exact
    # periodic padding by up to 4e-6: 1e-4 mm near t = 0, 1e-9 mm away from the padding.
    y, c24 = _raw_rail(data.rail)
    for u in np.linspace(0.0, 0.999, 37):
        span = int(np.searchsorted(y, u, side="right") - 1)
        tol = 1e-9 if 7 <= span <= 20 else 1e-3
        assert np.abs(knots.evaluate(cp, [u])[0] - _deboor(y, c24, u, span)).max() < tol, u
    # The top: README (0.77, 56.70, 4.04) at u ~ 0.02 is r(0.02); the exact max of y is at
    # u = 0.01975, (0.70, 56.704, 4.043): the top is flat (y differs by 5e-4 mm), so x moves.
    assert np.abs(knots.evaluate(cp, [0.02])[0] - (0.77, 56.70, 4.04)).max() < 0.006
    t = np.linspace(0.0, 0.1, 20001)
    p = knots.evaluate(cp, t)
    top = int(np.argmax(p[:, 1]))
    assert abs(t[top] - 0.02) < 0.001 and abs(p[top, 1] - 56.70) < 0.006 and abs(p[top, 2] - 4.04) < 0.006


def test_rail_is_periodic_c2_and_clockwise(data):
    knots, cp = md.read_rail(data.rail)
    y, c24 = _raw_rail(data.rail)
    # t = 0 and t = 1 in the file's own representation: rows 0..3 on [y3, y4) vs rows 20..23 on
    # [y23, y24); equal up to the 6-digit printing of the padded knots (1e-4 mm, relative 1e-5).
    for der, rel in ((0, 1e-5), (1, 1e-4), (2, 1e-3)):
        start, end = _deboor(y, c24, 0.0, 3, der), _deboor(y, c24, 1.0, 23, der)
        assert np.abs(start - end).max() < rel * np.abs(start).max(), der
    # C2 across every knot of our periodic representation (the wrap knot tau_0 included).
    for tk in knots.tau:
        for der in (0, 1, 2):
            left, right = knots.evaluate(cp, [tk - 1e-10], der)[0], knots.evaluate(cp, [tk + 1e-10], der)[0]
            assert np.abs(left - right).max() < 1e-6 * max(1.0, np.abs(left).max()), (tk, der)
    area = _signed_area_xy(knots.evaluate(cp, np.linspace(0, 1, 4000, endpoint=False)))
    assert area < 0.0 and abs(area + 5489.0) < 5.0  # clockwise seen from +z


def test_centerline_shares_the_rail_knots(data):
    line = md.read_centerline(data.centerline)
    assert line.shape == (2358, 3)
    assert np.allclose(line[0], [0.163576, 56.700001, 4.357320])
    assert _signed_area_xy(line) < 0.0  # clockwise, as the rail
    assert np.allclose(line.min(0), [-41.1, -37.9, -16.7], atol=0.06)
    assert np.allclose(line.max(0), [41.5, 56.7, 4.4], atol=0.06)
    t, tau = md.centerline_parameters(line)
    knots, _ = md.read_rail(data.rail)
    assert np.abs(tau - knots.tau).max() < 1e-6  # the generic rail was fitted with the same pieces
    assert t[line.shape[0] - 44] == 0.0  # origin: middle index of the last piece (2314)


# -- key profiles ----------------------------------------------------------------------------------


def test_key_cross_sections_read_exactly(data):
    rows = md.generic_key_profiles(data)
    assert rows.shape == (17, 9)
    assert np.array_equal(rows[0], [0, 0, 0.211993, 12.6324, 8.7907, 8.49157, 23.3286, -14.2398, 5.21357])
    assert np.array_equal(rows[7], [0, 0, 0.592664, 11.7548, 6.6581, 3.86957, 22.4987, -11.4594, 0.157491])
    P = ProfileParam
    assert np.all(rows[:, [P.B0_X, P.B0_Y]] == 0.0)
    assert rows[:, P.THETA].min() > -0.22 and rows[:, P.THETA].max() < 0.62
    assert 4.1 < rows[:, P.FLAP_LENGTH].min() and rows[:, P.FLAP_LENGTH].max() < 8.9
    assert 10.2 < rows[:, P.WALL_LENGTH].min() and rows[:, P.WALL_LENGTH].max() < 15.8
    assert len(md.GENERIC_KEY_T) == 17 and np.all(np.diff(md.GENERIC_KEY_T) > 0)


def test_profile_points_match_the_paper_bezier_halves(data):
    P = ProfileParam
    for row in md.generic_key_profiles(data):
        e1, p0, e2 = row[[P.FLAP_END_X, P.FLAP_END_Y]], row[[P.B0_X, P.B0_Y]], row[[P.WALL_END_X, P.WALL_END_Y]]
        assert np.allclose(profile_points(row, np.array([1.0, 0.5, 0.0])), [e1, p0, e2], atol=1e-12)
        # Paper: half 1 = Bezier(E1, P0 - L1 t, P0)(v), half 2 = Bezier(P0, P0 + L2 t, E2)(v - 1), u = 1 - v/2.
        t = np.array([np.cos(row[P.THETA]), np.sin(row[P.THETA])])
        v = np.linspace(0.0, 2.0, 41)
        s1, s2 = np.clip(v, 0, 1)[:, None], np.clip(v - 1, 0, 1)[:, None]
        h1 = (1 - s1) ** 2 * e1 + 2 * s1 * (1 - s1) * (p0 - row[P.FLAP_LENGTH] * t) + s1**2 * p0
        h2 = (1 - s2) ** 2 * p0 + 2 * s2 * (1 - s2) * (p0 + row[P.WALL_LENGTH] * t) + s2**2 * e2
        paper = np.where((v <= 1.0)[:, None], h1, h2)
        assert np.allclose(profile_points(row, 1.0 - v / 2.0), paper, atol=1e-12)


def test_key_cross_section_without_point0_and_wrong_degree(tmp_path):
    body = ("half1_point1_length_: 8.7907\ntangent_angle_: 0.211993\nhalf2_point1_length_: 12.6324\n"
            "half1_degree_: 2\nhalf2_degree_: 2\nhalf1_rest_size: 1\nhalf1_rest_: -14.2398  5.21357\n"
            "half2_rest_size: 1\nhalf2_rest_: 8.49157 23.3286\n")  # fmt: skip
    plain = tmp_path / "plain.txt"
    plain.write_text(body)
    shifted = tmp_path / "shifted.txt"
    shifted.write_text("point0: 1.5 -2\n" + body)
    a, b = md.read_key_cross_section(plain), md.read_key_cross_section(shifted)
    assert np.array_equal(a[[0, 1]], [0, 0]) and np.array_equal(b[[0, 1]], [1.5, -2.0])
    assert np.array_equal(a[2:], b[2:])
    cubic = tmp_path / "cubic.txt"
    cubic.write_text(body.replace("half2_degree_: 2", "half2_degree_: 3"))
    with pytest.raises(md.MaskdesignFormatError, match=r"cubic\.txt.*degree"):
        md.read_key_cross_section(cubic)


# -- connector rim, parameters, reference output ---------------------------------------------------


def test_boundaries_rotated_to_world(data):
    out = md.read_boundary(data.outside_boundary)
    ins = md.read_boundary(data.inside_boundary)
    assert out.shape == (128, 3) and ins.shape == (128, 3)
    assert np.allclose(out[0], [41.30, 10.14, 9.41], atol=0.006)
    assert np.allclose(out.min(0), [-49.6, -47.0, 3.4], atol=0.06)
    assert np.allclose(out.max(0), [49.1, 65.1, 27.5], atol=0.06)
    assert np.allclose(ins.min(0), [-46.3, -43.7, 2.8], atol=0.06)
    assert np.allclose(ins.max(0), [45.9, 61.4, 26.8], atol=0.06)
    assert _signed_area_xy(out) > 0.0 and _signed_area_xy(ins) > 0.0  # counter-clockwise seen from +z


def test_parameters(data):
    prm = md.read_parameters(data.parameters)
    assert list(prm) == list(md.PARAMETER_NAMES) and len(prm) == 21
    assert prm["cushion_max_iterations"] == 300 and isinstance(prm["cushion_max_iterations"], int)
    assert prm["rail_alignment_weight"] == 1e8 and prm["rail_angle_weight"] == 120.0
    assert prm["youngs_modulus_mpa"] == 1.11 and prm["poisson_ratio"] == 0.49 and prm["thickness_mm"] == 3.0
    assert prm["layer_count"] == 1 and prm["regularization_size_weight"] == 1e-6


def test_reference_surface_grid(data, boundary):
    ref = md.read_reference_surface(data.reference_surface)
    assert ref.shape == (300, 51, 3)
    rim = md.polyline_distance(ref[:, 50], boundary)
    assert rim.max() < 0.25 and rim.mean() < 0.1
    raw = boundary[:, [0, 2, 1]] * [1, -1, 1]  # back to the file's (unrotated) coordinates
    assert md.polyline_distance(ref[:, 50], raw).mean() > 20.0
    for column in ref:
        c = column - column.mean(0)
        normal = np.linalg.svd(c)[2][2]
        assert np.abs(c @ normal).max() < 1e-3 and abs(normal[2]) < 1e-3  # a vertical plane
    assert np.allclose(ref[0, 25], [-5.7, 54.3, 5.5], atol=0.06)
    assert ref[75, 25, 0] > 30 and ref[150, 25, 1] < -30 and ref[225, 25, 0] < -30


# -- the generic cushion ---------------------------------------------------------------------------


def test_generic_cushion_wall_end_on_the_rim(generic, boundary, data):
    raw = md.generic_key_profiles(data)
    P = ProfileParam
    keep = [c for c in range(9) if c not in (P.WALL_END_X, P.WALL_END_Y)]
    assert np.array_equal(generic.key_profiles[:, keep], raw[:, keep])
    # The paper code also overwrites E2 with its rim curve: the files' E2 are close to ours.
    ends = [P.WALL_END_X, P.WALL_END_Y]
    assert np.linalg.norm(generic.key_profiles[:, ends] - raw[:, ends], axis=1).max() < 1.0
    dist, _ = _rim_distance_rows(generic, md.GENERIC_FRAME_COUNT, boundary)
    keys = np.rint(md.GENERIC_KEY_T * md.GENERIC_FRAME_COUNT).astype(int)
    assert dist[keys].max() < 0.05  # on the rim at the keys (the frames the shell uses)
    # Between the 17 keys the cubic interpolation of the wall end leaves the rim by up to ~1.1 mm.
    assert dist.max() < 1.5 and dist.mean() < 0.4


def test_generic_shell_has_positive_volumes(generic):
    vol = _checked_volumes(generic)
    assert vol.min() > 0.01 * vol.mean()


def test_face_push(face_query, boundary, data):
    from warpmask.face.mesh import load_face

    push = md.face_push(face_query, boundary)
    face = load_face(data.face)
    vertex_push = md.face_push(face.vertices, boundary)
    # The rim lies in front of face1: d is its least exact distance to the triangles (NumPy,
    # tests/distance_reference.py), searched among the triangles near enough to hold it.
    edges = face.vertices[face.triangles] - face.vertices[np.roll(face.triangles, 1, axis=1)]
    radius = 4.0 * vertex_push + np.linalg.norm(edges, axis=-1).max()
    near = near_triangles(boundary, face.vertices, face.triangles, radius)
    d = unsigned_distance(boundary, face.vertices, near).min()
    assert d > 5.0  # in front of the skin, not touching it
    assert push == pytest.approx(d / 4.0, abs=1e-6)
    assert push - 1e-4 <= vertex_push < push + 0.5


# -- the initial custom design on face1 ------------------------------------------------------------


def test_initial_custom_rail_on_the_face(custom, face_query, data):
    d = custom.design
    line = md.read_centerline(data.centerline)
    moved = custom.projected_centerline - line
    assert np.abs(moved[:, :2]).max() == 0.0 and np.abs(moved[:, 2]).max() < 15.0  # along z only
    phi, _, rim = face_query.signed_distance(custom.projected_centerline)
    assert np.abs(phi).max() < 0.01 and not rim.any()  # every point on the skin (333 came up from behind it)
    assert custom.rail_rms < 1.0 and custom.rail_max < 3.0  # measured 0.61 / 2.32 mm
    phi, _, _ = face_query.signed_distance(d.trajectory(np.linspace(0, 1, 500, endpoint=False)))
    assert np.abs(phi).max() < 2.0 and np.abs(phi).mean() < 0.5
    generic_knots, _ = md.read_rail(data.rail)
    assert np.allclose(d.knots.tau, generic_knots.tau, atol=1e-6)


def test_initial_custom_key_profiles(custom, boundary):
    d = custom.design
    targets = np.array([1, 3, 6, 10, 14, 18, 22, 25, 27, 30, 33, 38, 43, 46, 49]) / 50
    assert np.allclose(d.key_t, targets) and np.allclose(md.custom_key_t(), targets)
    assert custom.key_rms.shape == (15,) and custom.key_rms.max() < 0.5 and custom.key_max.max() < 1.5
    assert np.all(d.key_profiles[:, [ProfileParam.B0_X, ProfileParam.B0_Y]] == 0.0)  # anchored on the rail
    dist, _ = _rim_distance_rows(d, md.CUSTOM_FRAME_COUNT, boundary)
    assert dist[np.rint(d.key_t * 50).astype(int)].max() < 0.2
    assert dist.max() < 3.0  # between the 15 keys, up to ~2.5 mm


def test_initial_custom_shell_has_positive_volumes(custom):
    vol = _checked_volumes(custom.design)
    assert vol.min() > 0.01 * vol.mean()


# -- errors ----------------------------------------------------------------------------------------


def test_missing_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="GenericCushion_rail.txt"):
        md.MaskdesignData.from_root(tmp_path)
    with pytest.raises(FileNotFoundError, match="nothere.txt"):
        md.read_rail(tmp_path / "nothere.txt")


def test_malformed_rail_is_named(tmp_path):
    knots, cp = _circle_rail()
    good = tmp_path / "good_rail.txt"
    good.write_text(_rail_text(knots, cp))
    k2, c2 = md.read_rail(good)
    assert np.allclose(k2.tau, knots) and np.allclose(c2, cp, atol=1e-4)
    short = tmp_path / "short_rail.txt"
    short.write_text(_rail_text(knots, cp, all_knots=PeriodicKnots(knots).extended()[:-1]))
    with pytest.raises(md.MaskdesignFormatError, match=r"short_rail\.txt.*all_knots_"):
        md.read_rail(short)
    padding = tmp_path / "padding_rail.txt"
    y = PeriodicKnots(knots).extended()
    y[0] += 0.01
    padding.write_text(_rail_text(knots, cp, all_knots=y))
    with pytest.raises(md.MaskdesignFormatError, match=r"padding_rail\.txt.*padding"):
        md.read_rail(padding)
    wrap = tmp_path / "wrap_rail.txt"
    wrap.write_text(_rail_text(knots, cp, wrap=cp[:4] + 1.0))
    with pytest.raises(md.MaskdesignFormatError, match=r"wrap_rail\.txt.*repeat"):
        md.read_rail(wrap)


def test_malformed_boundary_and_parameters_are_named(tmp_path):
    rim = tmp_path / "rim.txt"
    rim.write_text("{1, 2, 3}\n{4, 5}\n")
    with pytest.raises(md.MaskdesignFormatError, match=r"rim\.txt: line 2"):
        md.read_boundary(rim)
    prm = tmp_path / "parameters.txt"
    prm.write_text("# header\n" + "\n".join("1.0 # weight" for _ in range(20)))
    with pytest.raises(md.MaskdesignFormatError, match=r"parameters\.txt.*21.*20"):
        md.read_parameters(prm)
