"""Tetrahedral shell topology of the swept cushion (paper Sec. 4.1, Eq. 6).

Nodes are the samples (u_i, t_j, h_k) with id ``(k n_t + j) n_u + i``; t is periodic.  Each
hexahedral cell (i, j, k) is cut into five tetrahedra.  Which of the two five-tet patterns a cell
uses follows the parity of i + j + k, so the central tetrahedron always joins the four corners of
odd global parity: every face diagonal then joins the two odd corners of that face from both
sides, and neighbouring cells share their face triangles (a conforming mesh).  Around the periodic
t direction this needs n_t even (see :class:`warpmask.geometry.sweep.ShellResolution`).

Named node sets: the fixed connector nodes are the u = 0 edge (i = 0, all j, k); the contact
surface is the layer h = 0 (k = 0, the paper's k = 1); its triangles are the boundary faces of
the tets that lie in that layer.  The air side, where the therapy pressure acts, is the other
layer (k = n_h - 1).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from functools import lru_cache

import numpy as np

from warpmask.geometry.cushion import ShellGeometryError
from warpmask.geometry.sweep import ShellResolution

__all__ = [
    "ShellGeometryError",
    "ShellTopology",
    "build_topology",
    "checked_topology",
    "grid_tets",
    "boundary_faces",
    "face_usage",
    "tet_volumes",
]

# Corners of a cell as (di, dj, dk).
_CORNERS = np.array([[a, b, c] for c in (0, 1) for b in (0, 1) for a in (0, 1)])
# Corner tets around the even local corners (local parity 0), central tet on the odd ones.
_EVEN = [0, 3, 5, 6]  # (0,0,0), (1,1,0), (1,0,1), (0,1,1)
_ODD = [1, 2, 4, 7]  # (1,0,0), (0,1,0), (0,0,1), (1,1,1)


def _five_tets(central: list[int], corners: list[int]) -> list[list[int]]:
    tets = [list(central)]
    for c in corners:
        nbrs = [o for o in central if np.abs(_CORNERS[o] - _CORNERS[c]).sum() == 1]
        tets.append([c, *nbrs])
    return tets


_PATTERN_EVEN_CELL = _five_tets(_ODD, _EVEN)  # cell parity even: local odd corners are globally odd
_PATTERN_ODD_CELL = _five_tets(_EVEN, _ODD)


@dataclass(kw_only=True)
class ShellTopology:
    """Connectivity and named sets of the shell tet mesh (no positions).

    Attributes
    ----------
    resolution : ShellResolution
    tets : (M, 4) int32
        Node ids of every tetrahedron, positively oriented in parameter space (i, j, k).
    node_ijk : (N, 3) int32
        (i, j, k) sample index of every node.
    fixed : (N,) bool
        Connector nodes (u = 0 edge), held fixed by the fit.
    boundary_faces : (B, 3) int32
        Closed boundary of the shell, each triangle oriented outward of its tet.
    contact_faces : (C, 3) int32
        Boundary triangles of the contact surface (k = 0).
    surface_grid : (n_t, n_u) int32
        Node ids of the contact surface, row j = profile at t_j, column i = u_i.
    air_faces : (A, 3) int32
        Boundary triangles of the air side (k = n_h - 1), oriented outward of the cushion.
    """

    resolution: ShellResolution
    tets: np.ndarray
    node_ijk: np.ndarray
    fixed: np.ndarray
    boundary_faces: np.ndarray
    contact_faces: np.ndarray
    surface_grid: np.ndarray
    air_faces: np.ndarray

    @property
    def node_count(self) -> int:
        return self.resolution.node_count

    @property
    def tet_count(self) -> int:
        return int(self.tets.shape[0])


def grid_tets(shape: tuple[int, int, int], *, periodic_j: bool = False) -> np.ndarray:
    """Five-tet split of a structured grid of (n_i, n_j, n_k) nodes, node id (k n_j + j) n_i + i.

    Tets are positively oriented in index space (i, j, k).  With ``periodic_j`` the j direction
    closes (cells between j = n_j - 1 and 0; n_j must be even for a conforming split).
    """
    n_i, n_j, n_k = shape
    cj_count = n_j if periodic_j else n_j - 1
    i, j, k = np.meshgrid(np.arange(n_i - 1), np.arange(cj_count), np.arange(n_k - 1), indexing="ij")
    cells = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
    tets = []
    for pattern, parity in ((_PATTERN_EVEN_CELL, 0), (_PATTERN_ODD_CELL, 1)):
        sel = cells[cells.sum(axis=1) % 2 == parity]
        for tet in pattern:
            corner = _CORNERS[tet]  # (4, 3)
            ci = sel[:, None, 0] + corner[None, :, 0]
            cj = (sel[:, None, 1] + corner[None, :, 1]) % n_j
            ck = sel[:, None, 2] + corner[None, :, 2]
            ids = (ck * n_j + cj) * n_i + ci
            # Orientation in index space (before the periodic wrap).
            if np.linalg.det(corner[1:] - corner[0]) < 0:
                ids = ids[:, [0, 2, 1, 3]]
            tets.append(ids)
    return np.concatenate(tets).astype(np.int32)


def build_topology(resolution: ShellResolution) -> ShellTopology:
    """Tets, node indices and named sets of the shell for ``resolution`` (arrays of the
    caller's own: the topology of each resolution is built once per process, as its boundary
    search sorts every tet face, about 0.3 s at the export resolution)."""
    cached = _topology(resolution)
    return replace(
        cached,
        **{
            f.name: getattr(cached, f.name).copy()
            for f in fields(cached)
            if isinstance(getattr(cached, f.name), np.ndarray)
        },
    )


@lru_cache(maxsize=8)
def _topology(resolution: ShellResolution) -> ShellTopology:
    res = resolution
    tets = grid_tets((res.n_u, res.n_t, res.n_h), periodic_j=True)
    kk, jj, ii = np.meshgrid(np.arange(res.n_h), np.arange(res.n_t), np.arange(res.n_u), indexing="ij")
    node_ijk = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1).astype(np.int32)
    boundary = boundary_faces(tets)
    contact = _layer_faces(boundary, node_ijk, 0)
    grid = res.node_index(np.arange(res.n_u)[None, :], np.arange(res.n_t)[:, None], 0).astype(np.int32)
    return ShellTopology(
        air_faces=_layer_faces(boundary, node_ijk, res.n_h - 1),
        resolution=res,
        tets=tets,
        node_ijk=node_ijk,
        fixed=node_ijk[:, 0] == 0,
        boundary_faces=boundary,
        contact_faces=contact,
        surface_grid=grid,
    )


def _layer_faces(boundary: np.ndarray, node_ijk: np.ndarray, k: int) -> np.ndarray:
    """The boundary triangles whose three nodes lie in layer k."""
    return boundary[(node_ijk[:, 2] == k)[boundary].all(axis=1)]


_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward for a positive tet


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles used by exactly one tet, oriented outward (tets positively oriented)."""
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1].astype(np.int32)


def face_usage(tets: np.ndarray) -> np.ndarray:
    """How many tets use each distinct triangle (for conformity checks), (F,) int."""
    key = np.sort(tets[:, _TET_FACES].reshape(-1, 3), axis=1)
    _, counts = np.unique(key, axis=0, return_counts=True)
    return counts


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes (M,) [mm^3] of tets on node positions (N, 3) [mm]."""
    x = np.asarray(nodes, dtype=np.float64)[tets]
    return np.einsum("mi,mi->m", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0])) / 6.0


def checked_topology(
    nodes: np.ndarray, topology: ShellTopology, *, name: str = "cushion", min_volume_fraction: float = 1e-6
) -> ShellTopology:
    """Orient the tets positively on the rest nodes and check every rest volume is positive.

    The map from parameter space to space may reverse orientation as a whole (it depends on the
    direction of the trajectory), so the tets are flipped together when most volumes are
    negative.  Any tet left with a volume below ``min_volume_fraction`` times the mean volume is
    an error that names the worst tet and its (i, j, k).

    Returns the topology with tets (and so boundary faces) oriented positively on ``nodes``.
    """
    vol = tet_volumes(nodes, topology.tets)
    tets = topology.tets
    if np.sum(vol < 0) > vol.size // 2:
        tets = tets[:, [0, 2, 1, 3]]
        vol = -vol
    mean = float(np.mean(np.abs(vol)))
    worst = int(np.argmin(vol))
    if not np.isfinite(vol).all() or vol[worst] <= min_volume_fraction * mean:
        ijk = topology.node_ijk[tets[worst]].min(axis=0)
        bad = int(np.sum(vol <= min_volume_fraction * mean))
        raise ShellGeometryError(
            f"{name}: {bad} of {vol.size} rest tets are inverted or degenerate; the worst is tet {worst} "
            f"(cell i={ijk[0]}, j={ijk[1]}, k={ijk[2]}) with volume {vol[worst]:.3g} mm^3 "
            f"(mean {mean:.3g} mm^3). Reduce the profile curvature or thickness near there, or refine n_u/n_t."
        )
    if tets is topology.tets:
        return topology
    boundary = boundary_faces(tets)
    ijk, top = topology.node_ijk, topology.resolution.n_h - 1
    return replace(
        topology,
        tets=tets,
        boundary_faces=boundary,
        contact_faces=_layer_faces(boundary, ijk, 0),
        air_faces=_layer_faces(boundary, ijk, top),
    )
