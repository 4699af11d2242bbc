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
arrays precomputed on the host (:meth:`warpmask.face.mesh.FaceMesh.to_device`) and passed in
:class:`FaceField`.  (``wp.mesh_query_point_sign_normal`` accumulates normals of all candidates
within an epsilon of 1e-3 average edge lengths instead, and cannot tell the rim.)  A closest point
on the open rim (a boundary edge or a boundary vertex) means the query point lies beyond the scanned
skin: it is reported with ``rim = 1`` and a positive distance, so contact kernels treat it as "no
contact".

Contact kernels take ``field: face_sdf.FaceField`` as a parameter and call
:func:`face_signed_distance` per node; Warp's autodiff goes through it (``d phi / d x`` is the
sample's ``normal``).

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


@wp.struct
class FaceField:
    """Device view of a face surface for distance queries (built by ``FaceMesh.to_device``)."""

    mesh: wp.uint64
    """Id of the ``wp.Mesh`` of the skin (points [mm], flat triangle indices)."""
    tri_rim: wp.array(dtype=wp.int32)
    """(T,) bit e set when edge e of the triangle is a boundary edge."""
    vertex_rim: wp.array(dtype=wp.int32)
    """(V,) 1 for a vertex on the open rim (boundary vertex), else 0."""
    vertex_normals: wp.array(dtype=wp.vec3)
    """(V,) angle-weighted vertex pseudo-normals (unit)."""
    edge_normals: wp.array2d(dtype=wp.vec3)
    """(T, 3) pseudo-normal of edge e of triangle t (unit; sum of the adjacent face normals)."""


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
    pseudo = wp.cross(p1 - p0, p2 - p0)
    rim = 0
    if zv and zw:
        pseudo = field.vertex_normals[i0]
        rim = field.vertex_rim[i0]
    elif zu and zw:
        pseudo = field.vertex_normals[i1]
        rim = field.vertex_rim[i1]
    elif zu and zv:
        pseudo = field.vertex_normals[i2]
        rim = field.vertex_rim[i2]
    elif zw:
        pseudo = field.edge_normals[f, 0]
        rim = (field.tri_rim[f] >> 0) & 1
    elif zu:
        pseudo = field.edge_normals[f, 1]
        rim = (field.tri_rim[f] >> 1) & 1
    elif zv:
        pseudo = field.edge_normals[f, 2]
        rim = (field.tri_rim[f] >> 2) & 1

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


@wp.kernel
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


@wp.kernel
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
