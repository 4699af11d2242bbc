"""Small meshes for solver tests (no external data)."""

from __future__ import annotations

import numpy as np
import trimesh

from warpmask.face.mesh import FaceMesh, face_from_arrays
from warpmask.geometry.tetmesh import grid_tets


def box_mesh(size=(10.0, 10.0, 10.0), cells=(4, 4, 4), grading=None):
    """Nodes (N, 3) [mm] and tets (M, 4) of a box [0, size], split into 5 tets per cell.

    ``grading(t)`` maps [0, 1] onto [0, 1] per axis (to refine toward a corner or face).
    """
    axes = []
    for length, n in zip(size, cells):
        t = np.linspace(0.0, 1.0, n + 1)
        axes.append(length * (grading(t) if grading is not None else t))
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    nodes = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return nodes, grid_tets((cells[0] + 1, cells[1] + 1, cells[2] + 1))


def plane_face(z: float, half: float = 100.0, name: str = "plane", up: bool = True):
    """A square [-half, half]^2 at height z [mm], normals +z (or -z), as a face obstacle."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    t = np.array([[0, 1, 2], [0, 2, 3]]) if up else np.array([[0, 2, 1], [0, 3, 2]])
    mesh = trimesh.Trimesh(v, t, process=False).subdivide().subdivide().subdivide()
    return face_from_arrays(mesh.vertices, mesh.faces, name=name)


def sphere_face(center, radius: float, subdivisions: int = 5, name: str = "sphere"):
    """A closed sphere [mm] with outward normals, as a rigid indenter (not face-sized, so built
    without the face-size check)."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return FaceMesh(vertices=mesh.vertices + np.asarray(center), triangles=mesh.faces, name=name)
