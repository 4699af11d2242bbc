"""A parametric anthropometric headform: the default (synthetic) face of warpmask.

Real face scans cannot be committed to the project, so the default scene uses this synthetic face.
It is the front of a head as a smooth height field ``z(x, y)`` over a face-shaped region, with the
conventions of the shared faces: millimetres, +Y up, +Z out of the face, +X to the subject's left,
the nose tip (pronasale) exactly at the origin and the most forward point, triangles wound
counter-clockwise seen from the front so the normals point out of the head.  It is an open surface
with one boundary loop (forehead, temples, cheeks, jaw line and the underside of the chin); being a
height field it cannot intersect itself.

Shape model::

    z(x, y) = S(y) - (S(y) - E(y)) g(|x| / W(y))         base: rows curving back to the outline
            + R1(y) bell(x / w1(y))                      lower face: upper lip, lips, chin
            + R2(y) nose(x / w2(y))  or  R2(y) plateau(x / w2(y))   nose / lip line
            + sum of bumps                               eye sockets, beside the mouth, alae
    g(u) = a(y) u^2 + (1 - a(y)) u^6

* ``S(y)``: smooth base midline (forehead, brow, eye level, the cheek plane beside the nose, the
  upper lip, chin, underside of the chin); ``E(y)``: depth of the outline, whose half-width is
  ``W(y)``; ``a(y)``: roundness of a row (a flat cheek plane with steep sides at the level of the
  nose, a round muzzle at the mouth and chin);
* ``R1 = Q - S``: the measured midline ``Q`` of the lower face (upper lip, lower lip, mentolabial
  sulcus, chin) over the base, as a bell ``(1 - u^2)^3`` of half-width ``w1``;
* ``R2 = P - Q``: the measured midline profile ``P`` over the nose (nasal root at the sellion,
  dorsum, tip, columella down to the subnasale), with cross-section ``(1-u^2)^3 (1+3u^2)`` of
  half-width ``w2`` (the alae widen it at its base), and the lip line between the lips, flat
  across and ending at the mouth corners ``x = +-w2``;
* bumps ``(1 - r^2)^3`` over ellipses: eye sockets, hollows beside the mouth corners, alar lobules.

``S, E, W, a, w1, w2`` are natural cubic splines (C2) and ``R1, R2`` monotone cubic Hermite
interpolants (C1, no overshoot, exactly 0 outside their runs) of control values at anatomical
heights; every profile is C2 at its rim, so the surface is C1 everywhere (no creases; the largest
dihedral angle between neighbouring triangles shrinks with the edge length).

Calibration.  The MEDIUM control values were measured on the NIOSH medium digital headform
(Zhuang, Benson & Viscusi, Ergonomics 53(5), 2010; the ISO 16976-2 medium headform; U.S. public
domain): its midline profile at landmark heights and least-squares fits of the row shape to its
horizontal sections, rounded and smoothed by hand; no mesh data is stored.  LARGE maps the MEDIUM
shape onto the landmark heights, widths and depths measured on the NIOSH large headform.  SMALL is
one size step below MEDIUM (MEDIUM minus the MEDIUM-to-LARGE step in lengths, about 8 % less in
widths), since the small NIOSH headform is not available here.  Compared with the NIOSH meshes, the
front of the face (|x| <= 52 mm, the mask region) deviates by 1.1 mm RMS (MEDIUM) and 1.5 mm RMS
(LARGE) in depth.

Dimensions [mm], measured on the meshes (resolution 2 mm) with the landmarks of
:func:`warpmask.face.landmarks.detect_landmarks`, next to the same measures on the NIOSH meshes:

==============================================  =====  ======  =====  ===========  ==========
dimension                                       SMALL  MEDIUM  LARGE  NIOSH medium NIOSH large
==============================================  =====  ======  =====  ===========  ==========
face length, sellion-menton (vertical)          114.3  121.9   129.5  123.7        130.9
face width, front 60 mm between sn and sellion  121.6  128.7   134.0  127.4        132.4
nose protrusion, tip ahead of subnasale         14.1   15.7    16.9   14.7         15.7
nose breadth at the alae                        32.5   35.5    41.0   37.5         43.5
nasal height, sellion-subnasale                 51.0   54.0    55.5   52.5         52.5
mouth width, cheilion-cheilion (by design)      47.5   49.5    51.5   49.5         51.5
subnasale-pogonion (vertical)                   45.5   52.5    61.0   53.0         62.5
==============================================  =====  ======  =====  ===========  ==========
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from warpmask.face.mesh import FaceMesh, face_from_arrays


class HeadformSize(Enum):
    """Size categories of the headform (after the NIOSH / ISO 16976-2 headforms)."""

    SMALL = "small"
    MEDIUM = "medium"
    LARGE = "large"


# -- shape data (MEDIUM) --------------------------------------------------------------------------
# Knot tables (y [mm], value); see the module docstring for the model.  Measured on the NIOSH
# medium headform and smoothed; NaN marks the ends of a relief, where it is 0.
_BASE = np.array(  # S(y): smooth base midline [mm] (brow, eye level, cheek plane, muzzle, chin)
    [
        (-85.0, -53.0),
        (-80.0, -35.0),
        (-75.0, -28.5),
        (-65.0, -24.5),
        (-45.0, -20.5),
        (-25.0, -21.0),
        (0.0, -26.5),
        (20.0, -30.5),
        (30.0, -31.0),
        (46.0, -20.0),
        (56.0, -18.8),
        (75.0, -21.0),
        (100.0, -31.0),
    ]
)
_EDGE = np.array(  # E(y): depth of the outline [mm]; the row falls D = S - E from the base
    [
        (-85.0, -55.0),
        (-80.0, -45.0),
        (-70.0, -57.0),
        (-55.0, -66.0),
        (-35.0, -67.0),
        (-15.0, -60.0),
        (5.0, -60.0),
        (25.0, -67.0),
        (45.0, -71.0),
        (70.0, -80.0),
        (100.0, -89.0),
    ]
)
_OUTLINE = np.array(  # W(y): half-width of the outline [mm]
    [
        (-85.0, 10.0),
        (-80.0, 18.0),
        (-72.0, 32.0),
        (-62.0, 46.0),
        (-45.0, 56.0),
        (-25.0, 61.0),
        (0.0, 64.0),
        (30.0, 67.0),
        (60.0, 66.5),
        (100.0, 62.0),
    ]
)
_ROUND = np.array(  # a(y): share of the round term a u^2 in the row shape
    [(-85.0, 0.90), (-60.0, 0.85), (-42.0, 0.70), (-25.0, 0.68), (0.0, 0.45), (25.0, 0.50), (60.0, 0.58), (100.0, 0.90)]
)
_MIDLINE = np.array(  # Q(y): midline of the lower face without the lip line [mm]; relief Q - S
    [
        (-85.0, -53.0),
        (-80.0, -35.0),
        (-75.2, -28.0),
        (-68.7, -23.6),
        (-62.0, -22.3),
        (-54.0, -21.3),
        (-46.0, -15.3),
        (-38.0, -14.9),
        (-30.0, -13.3),
        (-22.0, -15.0),
        (-15.7, -18.0),
        (-8.0, np.nan),
        (0.0, np.nan),
    ]
)
_BROAD_WIDTH = np.array(  # w1(y): half-width of the lower-face relief (lips, chin) [mm]
    [
        (-85.0, 12.0),
        (-80.0, 20.0),
        (-75.0, 27.0),
        (-68.7, 31.0),
        (-54.0, 30.0),
        (-38.0, 31.0),
        (-22.0, 28.0),
        (-15.7, 22.0),
        (-8.0, 20.0),
        (0.0, 20.0),
    ]
)
_PROFILE = np.array(  # P(y): full midline where it differs from Q: lip line, nose [mm]
    [
        (-52.0, np.nan),
        (-45.0, np.nan),
        (-38.0, -16.9),
        (-31.0, np.nan),
        (-19.5, np.nan),
        (-15.7, -14.8),
        (-12.0, -9.8),
        (-8.0, -3.4),
        (-4.0, -0.9),
        (0.0, 0.0),
        (4.0, -1.2),
        (10.0, -5.5),
        (20.0, -12.3),
        (28.0, -18.0),
        (34.0, -21.2),
        (37.1, -21.5),
        (41.0, -21.1),
        (46.5, np.nan),
        (50.0, np.nan),
    ]
)
_NARROW_WIDTH = np.array(  # w2(y): half-width of the narrow relief: mouth corners, nose [mm]
    [
        (-52.0, 21.0),
        (-45.0, 22.0),
        (-38.0, 24.75),
        (-31.0, 22.0),
        (-19.5, 12.0),
        (-15.7, 15.0),
        (-12.0, 16.0),
        (-8.0, 21.0),
        (-4.0, 22.0),
        (0.0, 21.0),
        (4.0, 19.0),
        (10.0, 17.5),
        (20.0, 15.0),
        (28.0, 11.5),
        (34.0, 11.0),
        (37.1, 11.5),
        (41.0, 13.0),
        (46.5, 14.0),
        (50.0, 14.0),
    ]
)
_HOLLOWS = (
    dict(x=20.0, y=32.0, half_x=15.0, half_y=12.0, height=-3.0),  # eye sockets
    dict(x=26.0, y=-46.0, half_x=11.0, half_y=13.0, height=-3.0),  # beside the mouth corners, lower lip
)
"""Symmetric pairs of bumps centred at (+-x, y) [mm], half-axes half_x, half_y, height [mm]."""
_ALA = dict(x=16.0, y=-7.0, half_x=7.5, half_y=6.0)
"""Alar lobules (the wings of the nostrils): bumps at (+-x, y) [mm]; their height is per size."""
_MOUTH_WIDTH = 49.5
"""Mouth width of MEDIUM [mm]: twice the half-width of the lip line in ``_NARROW_WIDTH``."""
_NOSE_FROM = -30.0
"""Narrow-relief knots above this height [mm] (MEDIUM) belong to the nose, below to the lip line."""
_ANCHORS = np.array([-85.0, -68.7, -54.0, -44.6, -38.0, -15.7, 0.0, 37.1, 100.0])
"""Landmark heights of MEDIUM [mm]: lower rim (menton), pogonion, mentolabial sulcus, labrale
inferius, stomion, subnasale, tip, sellion, upper rim.  Other sizes map them to their own heights
(linearly in between)."""


@dataclass(frozen=True, kw_only=True)
class _SizeSpec:
    """How a size differs from MEDIUM.

    ``anchors``: the heights of ``_ANCHORS`` for this size [mm]; ``depth``: depth added at the
    anchors [mm] (interpolated between them) to the base S and the outline E, so a negative value
    deepens the face beside and behind the nose; ``midline_depth``: the same for the midline of the
    lower face (Q and the lip line); ``width``: factor on the outline, the relief widths of the
    lower face and the positions of the eye and mouth hollows; ``falloff``: factor on the fall
    ``S - E`` of the rows; ``nose_depth`` / ``nose_width``: factors on the nose relief and its
    width; ``mouth_width``: distance between the mouth corners [mm]; ``ala_height``: height of the
    alar lobules over the nose relief [mm].
    """

    anchors: np.ndarray
    depth: np.ndarray
    midline_depth: np.ndarray
    width: float = 1.0
    falloff: float = 1.0
    nose_depth: float = 1.0
    nose_width: float = 1.0
    mouth_width: float = _MOUTH_WIDTH
    ala_height: float


_SIZES = {
    HeadformSize.MEDIUM: _SizeSpec(
        anchors=_ANCHORS, depth=np.zeros(len(_ANCHORS)), midline_depth=np.zeros(len(_ANCHORS)), ala_height=1.5
    ),
    # NIOSH large headform: landmark heights, outline widths and depths measured on it.
    HeadformSize.LARGE: _SizeSpec(
        anchors=np.array([-90.5, -75.9, -60.2, -46.0, -42.5, -13.9, 0.0, 39.2, 102.0]),
        depth=np.array([2.5, -3.5, -9.0, -6.5, -6.0, -4.5, -5.0, -1.0, -1.5]),
        midline_depth=np.array([2.5, -4.2, -8.2, -4.4, -4.1, -0.8, 0.0, 0.0, 0.0]),
        ala_height=3.5,
        width=1.12,
        falloff=1.15,
        nose_width=1.15,
        mouth_width=51.5,
    ),
    # One step below MEDIUM: MEDIUM minus the MEDIUM-to-LARGE step in lengths, 8 % narrower.
    HeadformSize.SMALL: _SizeSpec(
        anchors=np.array([-79.5, -61.5, -47.8, -39.4, -33.5, -14.8, 0.0, 35.0, 98.0]),
        depth=np.array([0.0, 1.0, 2.0, 1.5, 1.5, 1.5, 1.5, 0.0, 0.0]),
        midline_depth=np.array([0.0, 2.0, 3.0, 2.0, 2.0, 0.4, 0.0, 0.0, 0.0]),
        ala_height=1.0,
        width=0.92,
        falloff=0.9,
        nose_depth=0.94,
        nose_width=0.92,
        mouth_width=47.5,
    ),
}


# -- interpolation -------------------------------------------------------------------------------
class _Pchip:
    """Monotone cubic Hermite interpolant (Fritsch-Carlson), C1; constant beyond the knots."""

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if np.any(np.diff(x) <= 0.0):
            raise ValueError("knots must increase")
        h = np.diff(x)
        delta = np.diff(y) / h
        m = np.zeros_like(y)
        for k in range(1, len(x) - 1):
            if delta[k - 1] * delta[k] > 0.0:
                w1, w2 = 2 * h[k] + h[k - 1], h[k] + 2 * h[k - 1]
                m[k] = (w1 + w2) / (w1 / delta[k - 1] + w2 / delta[k])
        m[0] = _pchip_end(h[0], h[1], delta[0], delta[1]) if len(x) > 2 else delta[0]
        m[-1] = _pchip_end(h[-1], h[-2], delta[-1], delta[-2]) if len(x) > 2 else delta[-1]
        self.x, self.y, self.m = x, y, m

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(t, dtype=np.float64), self.x[0], self.x[-1])
        k = np.clip(np.searchsorted(self.x, t, side="right") - 1, 0, len(self.x) - 2)
        h = self.x[k + 1] - self.x[k]
        s = (t - self.x[k]) / h
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s * s * (3 - 2 * s)
        h11 = s * s * (s - 1)
        return h00 * self.y[k] + h10 * h * self.m[k] + h01 * self.y[k + 1] + h11 * h * self.m[k + 1]


def _pchip_end(h0: float, h1: float, d0: float, d1: float) -> float:
    m = ((2 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
    if np.sign(m) != np.sign(d0):
        return 0.0
    if np.sign(d0) != np.sign(d1) and abs(m) > abs(3 * d0):
        return 3 * d0
    return m


class _Cubic:
    """Natural cubic spline (C2) through the knots; constant beyond them."""

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if np.any(np.diff(x) <= 0.0):
            raise ValueError("knots must increase")
        n = len(x)
        h = np.diff(x)
        A = np.zeros((n, n))
        rhs = np.zeros(n)
        A[0, 0] = A[-1, -1] = 1.0
        for k in range(1, n - 1):
            A[k, k - 1], A[k, k], A[k, k + 1] = h[k - 1], 2 * (h[k - 1] + h[k]), h[k]
            rhs[k] = 6 * ((y[k + 1] - y[k]) / h[k] - (y[k] - y[k - 1]) / h[k - 1])
        self.x, self.y, self.m = x, y, np.linalg.solve(A, rhs)  # m: second derivatives

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(t, dtype=np.float64), self.x[0], self.x[-1])
        k = np.clip(np.searchsorted(self.x, t, side="right") - 1, 0, len(self.x) - 2)
        h = self.x[k + 1] - self.x[k]
        a, b = (self.x[k + 1] - t) / h, (t - self.x[k]) / h
        return a * self.y[k] + b * self.y[k + 1] + ((a**3 - a) * self.m[k] + (b**3 - b) * self.m[k + 1]) * h * h / 6


def _plateau(u: np.ndarray) -> np.ndarray:
    """1 at u = 0 falling C2-smoothly to 0 at |u| = 1, flat on top: ``1 - smootherstep(u^2)``."""
    t = np.minimum(np.abs(u), 1.0) ** 2
    return (1.0 - t) ** 3 * (1.0 + 3.0 * t + 6.0 * t * t)


def _bell(u: np.ndarray) -> np.ndarray:
    """1 at u = 0 falling C2-smoothly to 0 at |u| = 1, bell-shaped: ``(1 - u^2)^3``."""
    t = np.minimum(np.abs(u), 1.0) ** 2
    return (1.0 - t) ** 3


def _nose(u: np.ndarray) -> np.ndarray:
    """Cross-section of the nose, between :func:`_bell` and :func:`_plateau`: ``(1-u^2)^3 (1+3u^2)``."""
    t = np.minimum(np.abs(u), 1.0) ** 2
    return (1.0 - t) ** 3 * (1.0 + 3.0 * t)


# -- the surface ---------------------------------------------------------------------------------
class _Surface:
    """The height field of one size (before the nose tip is moved to the origin)."""

    def __init__(self, spec: _SizeSpec) -> None:
        def y_of(y):
            return np.interp(y, _ANCHORS, spec.anchors)

        base_depth = _Pchip(spec.anchors, spec.depth)
        midline_depth = _Pchip(spec.anchors, spec.midline_depth)

        def spline(table, scale=1.0, deepen=None):
            y = y_of(table[:, 0])
            v = table[:, 1] * scale + (deepen(y) if deepen is not None else 0.0)
            return _Cubic(y, v), y, v

        self.S, _, _ = spline(_BASE, deepen=base_depth)
        self.E, _, _ = spline(_EDGE, deepen=base_depth)
        self.falloff = spec.falloff
        self.W, yw, _ = spline(_OUTLINE, spec.width)
        self.a, _, _ = spline(_ROUND)
        self.y_range = (yw[0], yw[-1])
        _, yq, q = spline(_MIDLINE, deepen=midline_depth)
        self.R1 = _Pchip(yq, np.where(np.isnan(q), 0.0, q - self.S(yq)))
        self.w1, _, _ = spline(_BROAD_WIDTH, spec.width)
        _, yp, pz = spline(_PROFILE, deepen=midline_depth)
        nose = _PROFILE[:, 0] > _NOSE_FROM
        pz[nose] = _PROFILE[nose, 1]  # the nose profile is relative to the tip
        r2 = np.where(np.isnan(pz), 0.0, pz - self.S(yp) - self.R1(yp))
        r2[nose] *= spec.nose_depth
        self.R2 = _Pchip(yp, r2)
        widths = _NARROW_WIDTH[:, 1] * np.where(
            _NARROW_WIDTH[:, 0] > _NOSE_FROM, spec.nose_width, spec.mouth_width / _MOUTH_WIDTH
        )
        self.w2 = _Cubic(y_of(_NARROW_WIDTH[:, 0]), widths)
        self.nose_from = float(y_of(_NOSE_FROM))
        self.bumps = [dict(h, x=h["x"] * spec.width, y=float(y_of(h["y"]))) for h in _HOLLOWS]
        ala = {k: _ALA[k] * spec.nose_width for k in ("x", "half_x", "half_y")}
        self.bumps.append(dict(ala, y=float(y_of(_ALA["y"])), height=spec.ala_height))

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Depth z [mm] at (x, y) [mm] inside the outline."""
        ax = np.abs(x)
        u = np.minimum(ax / self.W(y), 1.0)
        a = self.a(y)
        g = a * u**2 + (1.0 - a) * u**6
        z = (
            self.S(y)
            - self.falloff * (self.S(y) - self.E(y)) * g
            + self.R1(y) * _bell(x / self.w1(y))
            + self.R2(y) * np.where(y > self.nose_from, _nose(x / self.w2(y)), _plateau(x / self.w2(y)))
        )
        for b in self.bumps:
            z = z + b["height"] * _bell(np.hypot((ax - b["x"]) / b["half_x"], (y - b["y"]) / b["half_y"]))
        return z


def make_headform(size: HeadformSize = HeadformSize.MEDIUM, *, resolution_mm: float = 2.0) -> FaceMesh:
    """Triangulate the headform of a size.

    Parameters
    ----------
    size
        Size category.
    resolution_mm
        Target edge length [mm], 0.5-10: rows are spaced by this arc length along the midline and
        the vertices of a row by this arc length along the row, so the median edge is about
        ``resolution_mm``.

    Returns
    -------
    FaceMesh
        Open surface [mm] named ``headform_<size>``, nose tip at the origin.
    """
    if not isinstance(size, HeadformSize):
        raise TypeError(f"size must be a HeadformSize, got {size!r}")
    if not 0.5 <= resolution_mm <= 10.0:
        raise ValueError(f"resolution_mm must be in [0.5, 10] mm, got {resolution_mm!r}")
    surf = _Surface(_SIZES[size])
    # Move the most forward point of the midline (a strict maximum) to the origin.
    y_tip = _tip_height(surf)
    z_tip = float(surf(np.zeros(1), np.full(1, y_tip))[0])

    def depth(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return surf(x, y + y_tip) - z_tip

    def stations(y0: float, y1: float) -> np.ndarray:
        y = np.linspace(y0, y1, 4001)
        return _even_arc(y, depth(np.zeros_like(y), y), resolution_mm)

    lo, hi = surf.y_range[0] - y_tip, surf.y_range[1] - y_tip
    rows = []
    for y in np.concatenate([stations(lo, 0.0)[:-1], stations(0.0, hi)]):  # a row through the tip
        xs = np.linspace(0.0, float(surf.W(y + y_tip)), 2001)
        half = _even_arc(xs, depth(xs, np.full_like(xs, y)), resolution_mm)
        x = np.concatenate([-half[:0:-1], half])
        rows.append(np.column_stack([x, np.full_like(x, y), depth(x, np.full_like(x, y))]))
    vertices, triangles = _stitch(rows)
    return face_from_arrays(vertices, triangles, name=f"headform_{size.value}")


def _tip_height(surf: _Surface) -> float:
    """Height [mm] of the most forward point of the midline near y = 0 (to ~1e-7 mm)."""
    lo, hi = -6.0, 6.0
    for _ in range(4):
        y = np.linspace(lo, hi, 201)
        k = int(np.argmax(surf(np.zeros_like(y), y)))
        lo, hi = y[max(k - 1, 0)], y[min(k + 1, len(y) - 1)]
    return float(0.5 * (lo + hi))


def _even_arc(t: np.ndarray, z: np.ndarray, spacing: float) -> np.ndarray:
    """Parameters along the sampled curve ``(t, z)`` spaced by ``spacing`` [mm] of arc length, ends kept."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(t), np.diff(z)))])
    n = max(1, int(round(arc[-1] / spacing)))
    return np.interp(np.linspace(0.0, arc[-1], n + 1), arc, t)


def _stitch(rows: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate consecutive rows (each ordered by x, rows by increasing y), counter-clockwise."""
    offsets = np.cumsum([0] + [len(r) for r in rows])
    triangles = []
    for j in range(len(rows) - 1):
        a, b = rows[j], rows[j + 1]
        i = k = 0
        while i < len(a) - 1 or k < len(b) - 1:
            advance_a = k == len(b) - 1 or (
                i < len(a) - 1 and np.linalg.norm(a[i + 1] - b[k]) <= np.linalg.norm(b[k + 1] - a[i])
            )
            if advance_a:
                triangles.append((offsets[j] + i, offsets[j] + i + 1, offsets[j + 1] + k))
                i += 1
            else:
                triangles.append((offsets[j] + i, offsets[j + 1] + k + 1, offsets[j + 1] + k))
                k += 1
    return np.vstack(rows), np.array(triangles, dtype=np.int32)
