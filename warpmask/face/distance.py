"""A face on a Warp device: its signed distance (float32 and float64, one :class:`FaceField`
view, :mod:`warpmask.kernels.face_distance`) and ray casts against it.  Lengths in mm."""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmask.face.mesh import FaceMesh
from warpmask.kernels import face_distance


class FaceQuery:
    """A :class:`FaceMesh` on a Warp device: signed distance and ray casts.

    Holds the ``wp.Mesh`` and every array it and :attr:`field` reference, so they stay alive as
    long as this object.  Pass :attr:`field` (a :class:`warpmask.kernels.face_distance.FaceField`) to
    kernels that call :func:`warpmask.kernels.face_distance.face_signed_distance`.
    """

    def __init__(self, face: FaceMesh, device: str | None = None) -> None:
        self.face = face
        self.device = wp.get_device(device)
        d = self.device
        self.points = wp.array(face.vertices.astype(np.float32), dtype=wp.vec3, device=d)
        self.indices = wp.array(face.triangles.ravel(), dtype=wp.int32, device=d)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)
        field_ = face_distance.FaceField()
        field_.mesh = self.mesh.id
        field_.points = wp.array(face.vertices.astype(np.float64), dtype=wp.vec3d, device=d)
        field_.triangles = wp.array(face.triangles.astype(np.int32), dtype=wp.int32, device=d)
        field_.vertex_normals = wp.array(face.vertex_pseudo_normals.astype(np.float64), dtype=wp.vec3d, device=d)
        field_.edge_normals = wp.array(face.edge_pseudo_normals.astype(np.float64), dtype=wp.vec3d, device=d)
        field_.tri_rim = wp.array(face.rim_flags, dtype=wp.int32, device=d)
        field_.vertex_rim = wp.array(face.boundary_vertices.astype(np.int32), dtype=wp.int32, device=d)
        self.field = field_  # the struct holds its arrays, so they live as long as this object

    def signed_distance(
        self, points: np.ndarray, *, max_dist: float = 1.0e4
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance of points to the skin.

        Parameters
        ----------
        points
            Query points [mm], shape (N, 3).
        max_dist
            Search radius [mm]; points with no skin within it get ``phi = max_dist``,
            ``closest = point`` and ``rim = False``.

        Returns
        -------
        phi
            Signed distance [mm], shape (N,): > 0 in front of the skin, < 0 behind it; a point whose
            closest feature is the open rim gets ``+distance``.
        closest
            Closest skin point [mm], shape (N, 3).
        rim
            Shape (N,), bool: the closest feature lies on the open rim (no contact).
        """
        x = _points_arg(points, "points")
        n = len(x)
        d = self.device
        phi = wp.empty(n, dtype=float, device=d)
        closest = wp.empty(n, dtype=wp.vec3, device=d)
        rim = wp.empty(n, dtype=wp.int32, device=d)
        wp.launch(
            face_distance.face_signed_distance_kernel,
            dim=n,
            inputs=[self.field, wp.array(x.astype(np.float32), dtype=wp.vec3, device=d), float(max_dist)],
            outputs=[phi, closest, rim],
            device=d,
        )
        return phi.numpy().astype(np.float64), closest.numpy().astype(np.float64), rim.numpy().astype(bool)

    def raycast(
        self, origins: np.ndarray, directions: np.ndarray, max_dist: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First intersection of rays with the skin (either side of a triangle counts).

        Parameters
        ----------
        origins
            Ray origins [mm], shape (N, 3) (or (3,), broadcast against ``directions``).
        directions
            Ray directions, shape (N, 3) (or (3,)); normalised here, must be non-zero.
        max_dist
            Longest ray [mm].

        Returns
        -------
        hit
            Shape (N,), bool.
        points
            Hit points [mm], shape (N, 3) (``origin + max_dist * direction`` for a miss).
        t
            Distance along the unit direction [mm], shape (N,) (``max_dist`` for a miss).
        """
        hit, points, t, _ = self.raycast_faces(origins, directions, max_dist)
        return hit, points, t

    def raycast_faces(
        self, origins: np.ndarray, directions: np.ndarray, max_dist: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`raycast` plus the index of the triangle hit, shape (N,) int (-1 for a miss)."""
        o = np.asarray(origins, dtype=np.float64)
        dvec = np.asarray(directions, dtype=np.float64)
        o, dvec = np.broadcast_arrays(o, dvec)
        o = _points_arg(o, "origins")
        dvec = _points_arg(dvec, "directions")
        norm = np.linalg.norm(dvec, axis=1)
        if np.any(norm == 0.0):
            raise ValueError(f"raycast: direction {int(np.argmax(norm == 0.0))} is zero; give non-zero directions")
        return mesh_raycast(self.mesh, o, dvec / norm[:, None], max_dist, self.device)


def mesh_raycast(
    mesh: wp.Mesh, origins: np.ndarray, directions: np.ndarray, max_dist: float, device
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First hits of rays against any ``wp.Mesh`` (either side of a triangle counts): origins
    (N, 3) [mm], unit directions (N, 3), rays up to ``max_dist`` [mm]; returns what
    :meth:`FaceMesh.raycast_faces` does."""
    n = len(origins)
    hit = wp.empty(n, dtype=wp.int32, device=device)
    points = wp.empty(n, dtype=wp.vec3, device=device)
    t = wp.empty(n, dtype=float, device=device)
    face = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(
        face_distance.face_raycast_kernel,
        dim=n,
        inputs=[
            mesh.id,
            wp.array(np.asarray(origins).astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(np.ascontiguousarray(directions, dtype=np.float32), dtype=wp.vec3, device=device),
            float(max_dist),
        ],
        outputs=[hit, points, t, face],
        device=device,
    )
    return (
        hit.numpy().astype(bool),
        points.numpy().astype(np.float64),
        t.numpy().astype(np.float64),
        face.numpy().astype(np.int64),
    )


# -- loading and validation --------------------------------------------------------------------
def _points_arg(points, what: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape == (3,):
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{what} must have shape (N, 3) [mm], got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{what} must be finite [mm]; found NaN or infinity")
    return p
