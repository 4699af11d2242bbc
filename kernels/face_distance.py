"""Signed distance to an open face scan, and ray casts against it (Warp device code).

A face scan is an open triangle surface: it has an outer cut and often holes (mouth, eyes).  The
sign of the distance therefore cannot come from ray parity or a winding number.  It comes from the
angle-weighted pseudo-normal (Baerentzen & Aanaes, 2005) of the closest feature of the surface:

* closest point inside a triangle: the triangle's normal;
* closest point on an edge: the sum of the unit normals of the triangles sharing the edge;
* closest point on a vertex: the sum of the incident unit normals weighted by the triangle angles
  at the vertex.

The closest point comes from ``wp.mesh_query_point_no_sign``; its closest feature is read exactly
from the barycentric coordinates (two zero: a vertex, one zero: an edge) and its pseudo-normal from
arrays precomputed on the host (:class:`warpmask.face.distance.FaceQuery`) and passed in
:class:`FaceField`.  (``wp.mesh_query_point_sign_normal`` accumulates normals of all candidates
within an epsilon of 1e-3 average edge lengths instead, and cannot tell the rim.)  A closest point
on the open rim (a boundary edge or a boundary vertex) means the query point lies beyond the scanned
skin: it is reported with ``rim = 1`` and a positive distance, so contact kernels treat it as "no
contact".

One :class:`FaceField` serves two queries, which share the rim and pseudo-normal logic
(:func:`feature_on_rim`, :func:`feature_pseudo_normal`):

* :func:`face_signed_distance` in float32, the closest point from the ``wp.Mesh`` query's
  barycentric coordinates: host queries (landmarks, placement, the contact grid's band) and
  kernels that take ``field: face_distance.FaceField``; Warp's autodiff goes through it
  (``d phi / d x`` is the sample's ``normal``);
* :func:`face_sample64` in float64, the closest point on the query's triangle recomputed
  in float64 (Ericson's regions): the samples of the contact grid (:mod:`warpmask.kernels.contact`).

Conventions: millimetres; the triangle winding is counter-clockwise seen from outside the head, so
the normals point out of the skin and ``phi > 0`` in front of the skin, ``phi < 0`` behind it.
Triangle edge ``e`` of triangle ``(v0, v1, v2)`` is ``0 = (v0, v1)``, ``1 = (v1, v2)``,
``2 = (v2, v0)``; bit ``e`` of ``FaceField.tri_rim`` is set when that edge is a boundary edge.
"""

from __future__ import annotations

import warp as wp

# A barycentric coordinate at or below this counts as zero when classifying the closest feature
# (vertex / edge / triangle interior).  Warp reconstructs the third coordinate as 1 - u - v in
# float32, so an exact zero comes back as up to ~1e-7; 1e-6 of an edge (~3e-6 mm) is far below
# any length that matters for contact.
BARY_ZERO = wp.constant(1.0e-6)
ZERO = wp.constant(wp.float64(0.0))
ONE = wp.constant(wp.float64(1.0))
TINY = wp.constant(wp.float64(1.0e-12))


@wp.struct
class FaceField:
    """Device view of a face surface for distance queries (built by ``FaceQuery``), one for both
    precisions: the float32 ``wp.Mesh`` finds the closest triangle, the float64 arrays hold what
    the float64 query and both queries' rim and pseudo-normal logic read."""

    mesh: wp.uint64
    """Id of the ``wp.Mesh`` of the skin (float32 points [mm], flat triangle indices)."""
    points: wp.array(dtype=wp.vec3d)
    """(V,) vertices [mm]."""
    triangles: wp.array2d(dtype=wp.int32)
    """(T, 3) vertex ids, counter-clockwise seen from outside the head."""
    vertex_normals: wp.array(dtype=wp.vec3d)
    """(V,) angle-weighted vertex pseudo-normals (unit)."""
    edge_normals: wp.array2d(dtype=wp.vec3d)
    """(T, 3) pseudo-normal of edge e of triangle t (unit; sum of the adjacent face normals)."""
    tri_rim: wp.array(dtype=wp.int32)
    """(T,) bit e set when edge e of the triangle is a boundary edge."""
    vertex_rim: wp.array(dtype=wp.int32)
    """(V,) 1 for a vertex on the open rim (boundary vertex), else 0."""


# The closest feature of a triangle (v0, v1, v2): its interior, a vertex or an edge (edge e joins
# v_e and v_{e+1}).
FEATURE_INTERIOR = wp.constant(0)
FEATURE_EDGE_0 = wp.constant(4)


@wp.func
def feature_on_rim(field: FaceField, f: int, i0: int, i1: int, i2: int, feature: int):
    """1 when the closest feature (0 interior, 1/2/3 vertex i0/i1/i2, 4/5/6 edge 0/1/2 of
    triangle f) lies on the open rim, else 0."""
    if feature == 1:
        return field.vertex_rim[i0]
    if feature == 2:
        return field.vertex_rim[i1]
    if feature == 3:
        return field.vertex_rim[i2]
    if feature >= FEATURE_EDGE_0:
        return (field.tri_rim[f] >> (feature - FEATURE_EDGE_0)) & 1
    return 0


@wp.func
def feature_pseudo_normal(field: FaceField, f: int, i0: int, i1: int, i2: int, feature: int, interior: wp.vec3d):
    """The angle-weighted pseudo-normal of the closest feature (numbered as in
    :func:`feature_on_rim`); ``interior``, the triangle's normal, for its interior."""
    if feature == 1:
        return field.vertex_normals[i0]
    if feature == 2:
        return field.vertex_normals[i1]
    if feature == 3:
        return field.vertex_normals[i2]
    if feature >= FEATURE_EDGE_0:
        return field.edge_normals[f, feature - FEATURE_EDGE_0]
    return interior


@wp.struct
class FaceSample:
    """Result of :func:`face_signed_distance` for one point."""

    phi: float
    """Signed distance [mm]: > 0 in front of the skin (and on the rim), < 0 behind it."""
    closest: wp.vec3
    """Closest point on the skin [mm]."""
    normal: wp.vec3
    """Unit gradient of ``phi``: the direction that moves the point out of (or away from) the skin."""
    face: int
    """Index of the triangle holding the closest point; -1 when nothing lies within ``max_dist``."""
    rim: int
    """1 when the closest feature lies on the open rim (no contact), else 0."""


@wp.func
def face_signed_distance(field: FaceField, x: wp.vec3, max_dist: float):
    """Signed distance from ``x`` [mm] to the open face surface, searched up to ``max_dist`` [mm].

    Returns a :class:`FaceSample`.  When no triangle lies strictly closer than ``max_dist`` the
    sample has ``phi = max_dist``, ``closest = x``, ``normal = 0``, ``face = -1`` and ``rim = 0``.
    """
    out = FaceSample()
    out.phi = max_dist
    out.closest = x
    out.normal = wp.vec3(0.0)
    out.face = -1
    out.rim = 0

    query = wp.mesh_query_point_no_sign(field.mesh, x, max_dist)
    if not query.result:
        return out

    f = query.face
    u = query.u
    v = query.v
    w = 1.0 - u - v
    mesh = wp.mesh_get(field.mesh)
    i0 = mesh.indices[3 * f + 0]
    i1 = mesh.indices[3 * f + 1]
    i2 = mesh.indices[3 * f + 2]
    p0 = mesh.points[i0]
    p1 = mesh.points[i1]
    p2 = mesh.points[i2]
    c = u * p0 + v * p1 + w * p2

    # Closest feature: a vertex when two coordinates vanish, an edge when one does.
    zu = u <= BARY_ZERO
    zv = v <= BARY_ZERO
    zw = w <= BARY_ZERO
    feature = FEATURE_INTERIOR
    if zv and zw:
        feature = 1
    elif zu and zw:
        feature = 2
    elif zu and zv:
        feature = 3
    elif zw:
        feature = 4
    elif zu:
        feature = 5
    elif zv:
        feature = 6
    # The pseudo-normals are stored in float64; rounded to float32 here, they are the float32
    # values exactly (both round to nearest).
    pseudo = wp.vec3(feature_pseudo_normal(field, f, i0, i1, i2, feature, wp.vec3d(wp.cross(p1 - p0, p2 - p0))))
    rim = feature_on_rim(field, f, i0, i1, i2, feature)

    d = x - c
    dist = wp.length(d)
    sign = 1.0
    if rim == 0 and wp.dot(pseudo, d) < 0.0:
        sign = -1.0

    out.phi = sign * dist
    out.closest = c
    if dist > 0.0:
        out.normal = (sign / dist) * d
    else:
        out.normal = wp.normalize(pseudo)
    out.face = f
    out.rim = rim
    return out


# -- the float64 query (the contact grid's samples): the closest point in float64 -------------
@wp.func
def closest_on_triangle(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d):
    """Barycentric (wa, wb, wc) of the point of triangle abc closest to p, and its feature:
    0 interior, 1/2/3 vertex a/b/c, 4/5/6 edge ab/bc/ca (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= ZERO and d2 <= ZERO:
        return wp.vec3d(ONE, ZERO, ZERO), 1
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= ZERO and d4 <= d3:
        return wp.vec3d(ZERO, ONE, ZERO), 2
    vc = d1 * d4 - d3 * d2
    if vc <= ZERO and d1 >= ZERO and d3 <= ZERO:
        v = d1 / (d1 - d3)
        return wp.vec3d(ONE - v, v, ZERO), 4
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= ZERO and d5 <= d6:
        return wp.vec3d(ZERO, ZERO, ONE), 3
    vb = d5 * d2 - d1 * d6
    if vb <= ZERO and d2 >= ZERO and d6 <= ZERO:
        w = d2 / (d2 - d6)
        return wp.vec3d(ONE - w, ZERO, w), 6
    va = d3 * d6 - d5 * d4
    if va <= ZERO and (d4 - d3) >= ZERO and (d5 - d6) >= ZERO:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3d(ZERO, ONE - w, w), 5
    denom = ONE / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return wp.vec3d(ONE - v - w, v, w), 0


# What face_sample64 found within its search radius.
SAMPLE_SKIN = wp.constant(0)  # a closest point on the skin: phi is the signed distance
SAMPLE_RIM = wp.constant(1)  # the closest point lies on the open rim: beyond the scanned skin
SAMPLE_NONE = wp.constant(2)  # no skin within the radius


@wp.func
def face_sample64(field: FaceField, x: wp.vec3d, max_dist: wp.float64):
    """(phi [mm], unit gradient of phi, what was found: SAMPLE_*) at x, searching within
    max_dist [mm]; (max_dist, 0) on the rim or with no skin that near."""
    query = wp.mesh_query_point_no_sign(field.mesh, wp.vec3(float(x[0]), float(x[1]), float(x[2])), float(max_dist))
    if not query.result:
        return max_dist, wp.vec3d(), SAMPLE_NONE
    f = query.face
    i0 = field.triangles[f, 0]
    i1 = field.triangles[f, 1]
    i2 = field.triangles[f, 2]
    bary, feature = closest_on_triangle(x, field.points[i0], field.points[i1], field.points[i2])
    rim = feature_on_rim(field, f, i0, i1, i2, feature)
    if rim != 0:
        return max_dist, wp.vec3d(), SAMPLE_RIM
    p0 = field.points[i0]
    p1 = field.points[i1]
    p2 = field.points[i2]
    closest = bary[0] * p0 + bary[1] * p1 + bary[2] * p2
    pseudo = feature_pseudo_normal(field, f, i0, i1, i2, feature, wp.normalize(wp.cross(p1 - p0, p2 - p0)))
    offset = x - closest
    dist = wp.length(offset)
    if dist < TINY:
        return ZERO, pseudo, SAMPLE_SKIN
    if wp.dot(offset, pseudo) < ZERO:
        return -dist, -offset / dist, SAMPLE_SKIN
    return dist, offset / dist, SAMPLE_SKIN


@wp.kernel(enable_backward=False)  # host queries: never taped
def face_signed_distance_kernel(
    # Inputs:
    field: FaceField,
    points: wp.array(dtype=wp.vec3),
    max_dist: float,
    # Outputs:
    phi: wp.array(dtype=float),
    closest: wp.array(dtype=wp.vec3),
    rim: wp.array(dtype=wp.int32),
):
    """Signed distance ``phi`` [mm], closest skin point [mm] and rim flag of each point [mm]."""
    tid = wp.tid()
    s = face_signed_distance(field, points[tid], max_dist)
    phi[tid] = s.phi
    closest[tid] = s.closest
    rim[tid] = s.rim


@wp.kernel(enable_backward=False)  # host queries: never taped
def face_raycast_kernel(
    # Inputs:
    mesh: wp.uint64,
    origins: wp.array(dtype=wp.vec3),
    directions: wp.array(dtype=wp.vec3),
    max_dist: float,
    # Outputs:
    hit: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3),
    t: wp.array(dtype=float),
    face: wp.array(dtype=wp.int32),
):
    """First hit of each ray ``origins + t * directions`` (unit directions, ``t`` [mm] < ``max_dist``).

    Misses get ``hit = 0``, ``t = max_dist``, ``points = origin + max_dist * direction`` and
    ``face = -1``.
    """
    tid = wp.tid()
    o = origins[tid]
    dvec = directions[tid]
    q = wp.mesh_query_ray(mesh, o, dvec, max_dist)
    if q.result:
        hit[tid] = 1
        t[tid] = q.t
        points[tid] = o + q.t * dvec
        face[tid] = q.face
    else:
        hit[tid] = 0
        t[tid] = max_dist
        points[tid] = o + max_dist * dvec
        face[tid] = -1
