"""An independent reference for distances to a triangle mesh: exact point-triangle distances in
NumPy, sharing nothing with the library's Warp kernels (no wp.Mesh, no grid, no pseudo-normal).

The closest point of a triangle to p is p's projection on the triangle's plane where that falls
inside the triangle, else the closest point of one of its three edges.
"""

import numpy as np


def _segment_distance(p, u, v):
    """Distance (P, T) from points p (P, 1, 3) to the segments u-v (1, T, 3)."""
    e = v - u
    t = np.clip(np.einsum("ptc,ptc->pt", p - u, np.broadcast_to(e, (p.shape[0], *e.shape[1:]))) / (e * e).sum(-1), 0, 1)
    return np.linalg.norm(p - (u + t[..., None] * e), axis=-1)


def unsigned_distance(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, chunk: int = 16) -> np.ndarray:
    """The exact distance [mm] (P,) from each point (P, 3) [mm] to the triangle mesh."""
    a, b, c = (vertices[triangles[:, k]][None] for k in range(3))
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = np.asarray(points[s : s + chunk], dtype=np.float64)[:, None, :]
        height = ((p - a) * n).sum(-1)
        q = p - height[..., None] * n
        inside = np.ones(height.shape, dtype=bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(v - u, q - u) * n).sum(-1) >= 0.0
        edges = np.minimum(
            np.minimum(_segment_distance(p, a, b), _segment_distance(p, b, c)), _segment_distance(p, c, a)
        )
        out[s : s + chunk] = np.where(inside, np.abs(height), edges).min(axis=1)
    return out


def near_triangles(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, radius: float) -> np.ndarray:
    """The triangles with a vertex within ``radius`` [mm] of one of the points: enough to find the
    closest triangle of every point whose nearest vertex is within ``radius`` minus an edge."""
    near = np.zeros(len(vertices), dtype=bool)
    for s in range(0, len(points), 64):
        d = np.linalg.norm(vertices[None] - np.asarray(points[s : s + 64])[:, None], axis=-1)
        near |= (d < radius).any(axis=0)
    return triangles[near[triangles].any(axis=1)]
