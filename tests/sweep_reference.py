"""Independent float64 NumPy reference of the swept shell (paper Eq. 1-6), for tests only."""

from __future__ import annotations

import numpy as np

from warpmask.geometry.bspline import periodic_interpolation_matrix
from warpmask.geometry.cushion import CushionDesign, profile_points


def profile_derivative(params: np.ndarray, u: np.ndarray) -> np.ndarray:
    """dp/du of the two quadratic Bezier halves, (S, 2) [mm]."""
    b0 = params[[0, 1]]
    tangent = np.array([np.cos(params[2]), np.sin(params[2])])
    wall_end, flap_end = params[[5, 6]], params[[7, 8]]
    wall_mid, flap_mid = b0 + params[3] * tangent, b0 - params[4] * tangent
    out = []
    for x in np.atleast_1d(u):
        if x <= 0.5:
            s = 2.0 * x
            out.append(4.0 * ((1 - s) * (wall_mid - wall_end) + s * (b0 - wall_mid)))
        else:
            s = 2.0 * x - 1.0
            out.append(4.0 * ((1 - s) * (flap_mid - b0) + s * (flap_end - flap_mid)))
    return np.array(out)


def shell_nodes(design: CushionDesign, n_u: int, n_t: int, n_h: int, sweeps: int) -> np.ndarray:
    """Nodes (N, 3) [mm] with id (k n_t + j) n_u + i, computed without Warp."""
    n = design.normal
    t = np.arange(n_t) / n_t
    q = design.trajectory(t)
    dq = design.trajectory(t, 1)
    dq = dq - (dq @ n)[:, None] * n
    tan = dq / np.linalg.norm(dq, axis=1, keepdims=True)
    for _ in range(sweeps):
        tan = np.roll(tan, 1, axis=0) + 2 * tan + np.roll(tan, -1, axis=0)
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    r1 = np.cross(n[None, :], tan)
    prm = periodic_interpolation_matrix(design.key_t, t) @ design.key_profiles
    u = np.linspace(0.0, 1.0, n_u)
    h = np.linspace(0.0, design.thickness, n_h)
    out = np.zeros((n_h, n_t, n_u, 3))
    for j in range(n_t):
        p = profile_points(prm[j], u)
        dp = profile_derivative(prm[j], u)
        nrm = np.stack([-dp[:, 1], dp[:, 0]], axis=1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        for k in range(n_h):
            loc = p - h[k] * nrm
            out[k, j] = q[j] + loc[:, :1] * r1[j] + loc[:, 1:] * n
    return out.reshape(-1, 3)
