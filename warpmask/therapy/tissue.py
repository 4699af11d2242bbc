"""An optional soft-tissue layer over the rigid face (off unless a scene asks for it).

The paper's face is rigid.  Skin over bone is not: here a thin layer of tissue, of thickness h
[mm] and Young's modulus E_t [MPa] (uniform, or mapped per face vertex), is a Winkler
foundation.  A cushion node pressed a depth delta behind the undeformed skin feels the
pressure k delta, k = E_t / h [MPa/mm = N/mm^3], over its share A_i of the cushion's contact
surface (its rest area, held fixed): a node spring of stiffness k A_i [N/mm].  It acts in series
with the penalty spring 2 w_c of the rigid contact, so a stiff layer tends to the rigid face:
the node's contact weight (:meth:`SolverQuasiStatic.set_contact_weights`) is

    w_i = 1 / 2 (1 / (2 w_c) + 1 / (k A_i))^-1   [N/mm].

The penetration the fit reports is then the tissue's indentation, not a penalty artefact.  A
mapped layer gives E_t per vertex of the face mesh (a ``.npy`` file of one value per vertex, in
MPa); each node takes the value of the face vertex nearest to its closest skin point at rest.
Units: mm, N, MPa.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class TissueError(ValueError):
    """A tissue map cannot be used (the message names the file and the fix)."""


@dataclass(kw_only=True, frozen=True)
class TissueSettings:
    """A scene's ``[tissue]`` table: the layer's Young's modulus ``young`` [MPa] (or a per-vertex
    ``map`` of it, a ``.npy`` file) and its ``thickness`` [mm]."""

    young: float = 0.05
    thickness: float = 5.0
    map: Path | None = None

    @property
    def stiffness(self) -> float:
        """k = E_t / h of the uniform layer [N/mm^3]."""
        return self.young / self.thickness

    def to_mapping(self) -> dict:
        return {
            "young_MPa": None if self.map else self.young,
            "thickness_mm": self.thickness,
            "map": None if self.map is None else self.map.name,
        }


def vertex_moduli(settings: TissueSettings, face) -> np.ndarray:
    """(V,) E_t [MPa] of every vertex of ``face`` (a :class:`~warpmask.face.mesh.FaceMesh`)."""
    count = len(face.vertices)
    if settings.map is None:
        return np.full(count, settings.young)
    try:
        values = np.load(settings.map)
    except (OSError, ValueError) as exc:
        raise TissueError(
            f"{settings.map}: cannot read the tissue map ({exc}); give a .npy file of one Young's modulus [MPa] per "
            "face vertex"
        ) from None
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size != count:
        raise TissueError(
            f"{settings.map}: {values.size} values for a face of {count} vertices ({face.name}); the map needs one "
            "Young's modulus [MPa] per face vertex"
        )
    if not np.isfinite(values).all() or (values <= 0.0).any():
        raise TissueError(
            f"{settings.map}: the tissue map has {int(np.sum(~np.isfinite(values) | (values <= 0.0)))} values that "
            "are not positive finite moduli [MPa]"
        )
    if values.max() > 10.0:
        raise TissueError(
            f"{settings.map}: moduli up to {values.max():.3g} MPa are not soft tissue; give them in MPa (skin and "
            "fat: 0.005-0.5 MPa)"
        )
    return values


def contact_areas(model, triangles: np.ndarray | None = None) -> np.ndarray:
    """(D, N) [mm^2] each node's share (a third of its triangles) of the rest contact surface
    (``triangles`` (C, 3), default the shell's contact faces)."""
    tris = model.topology.contact_faces if triangles is None else np.asarray(triangles)
    rest = model.rest.numpy()
    p = rest[:, tris]  # (D, C, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0]), axis=-1)  # (D, C)
    out = np.zeros((model.design_count, model.node_count))
    for corner in range(3):
        for d in range(model.design_count):
            np.add.at(out[d], tris[:, corner], area[d] / 3.0)
    return out


def tissue_weights(
    model, settings: TissueSettings, contact_weight: float, *, triangles: np.ndarray | None = None
) -> np.ndarray:
    """(D, N) contact weight of every node [N/mm] with the layer (module docstring); nodes off
    the contact surface (``triangles``, default the shell's contact faces) keep ``contact_weight``."""
    area = contact_areas(model, triangles)
    rest = model.rest.numpy()
    weights = np.full(area.shape, float(contact_weight))
    for d in range(model.design_count):
        query = model.faces[model.design_face[d]]
        moduli = vertex_moduli(settings, query.face)
        on = np.flatnonzero(area[d] > 0.0)
        _, closest, _ = query.signed_distance(rest[d, on], max_dist=1.0e3)
        nearest = _nearest_vertex(query.face.vertices, closest)
        spring = moduli[nearest] / settings.thickness * area[d, on]  # k A_i [N/mm]
        weights[d, on] = 0.5 / (1.0 / (2.0 * contact_weight) + 1.0 / spring)
    return weights


def apply_tissue(solver, settings: TissueSettings | None) -> None:
    """Give ``solver`` the layer's contact weights (nothing without a layer)."""
    if settings is not None:
        solver.set_contact_weights(tissue_weights(solver.model, settings, solver.settings.contact_weight))


def _nearest_vertex(vertices: np.ndarray, points: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Index of the vertex nearest to each point (brute force in chunks: a few hundred nodes)."""
    v = np.asarray(vertices, dtype=np.float64)
    out = np.empty(len(points), dtype=np.int64)
    for start in range(0, len(points), chunk):
        q = points[start : start + chunk]
        out[start : start + chunk] = np.argmin(((q[:, None, :] - v[None, :, :]) ** 2).sum(axis=-1), axis=1)
    return out
