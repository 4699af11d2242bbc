"""Hertz contact of a rigid sphere on an elastic block: the fit against the analytic half-space solution.

Used by the study ``tools/hertz_study.py`` and by ``tests/test_hertz.py`` (the same cases).  Units: mm, N, MPa.
"""

from __future__ import annotations

import numpy as np
import trimesh

from warpmask.face.mesh import FaceMesh
from warpmask.geometry.tetmesh import grid_tets
from warpmask.sim.material import Material
from warpmask.sim.model import tet_mesh_model
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings

RADIUS = 10.0  # [mm] sphere
DEPTH = 0.4  # [mm] prescribed approach of the sphere (Hertz contact radius 2 mm)


def _axis(n: int, length: float, centred: bool, power: float = 1.5) -> np.ndarray:
    """Node coordinates on [0, length] (or [-length, length]) graded toward the contact."""
    t = np.linspace(0.0, 1.0, n + 1)
    if centred:
        s = 2.0 * t - 1.0
        return length * np.sign(s) * np.abs(s) ** power
    return length * (1.0 - (1.0 - t) ** power)


def sphere_indenter(center, radius: float, subdivisions: int = 5) -> FaceMesh:
    """A closed sphere [mm] with outward normals as the rigid obstacle (not face-sized, so built
    without the face-size check)."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return FaceMesh(vertices=mesh.vertices + np.asarray(center), triangles=mesh.faces, name="sphere")


def hertz_case(
    cells: int, *, size: float = 20.0, poisson: float = 0.3, young: float = 1.11, weight: float = 100.0, device="cpu"
) -> dict:
    """Indent a block [-size, size]^2 x [0, size] [mm] (bottom fixed, Young's modulus ``young`` [MPa],
    penalty weight ``weight`` [N/mm]) on a (cells, cells, cells/2) mesh graded toward the contact;
    compare with Hertz's half-space solution.

    Returns the measured and analytic total force [N] and contact radius [mm].  A finite block
    is stiffer than the half-space by roughly 4 a / size (measured), so the half-space limit is
    approached by extrapolating in ``size``.
    """
    HALF = HEIGHT = size
    xs = _axis(cells, HALF, True)
    zs = _axis(cells // 2, HEIGHT, False)
    z, y, x = np.meshgrid(zs, xs, xs, indexing="ij")
    nodes = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    tets = grid_tets((len(xs), len(xs), len(zs)))
    fixed = nodes[:, 2] <= 1e-9
    sphere = sphere_indenter([0.0, 0.0, HEIGHT + RADIUS - DEPTH], RADIUS)
    model = tet_mesh_model(nodes, tets, fixed, sphere, material=Material(young=young, poisson=poisson), device=device)
    settings = SolverSettings(
        contact_weight=weight,
        tolerance=1e-7,
        grid_spacing=0.25,
        grid_margin=1.0,
        grid_band=3.0,
        newton_iterations=60,
        cg_iterations=2000,
    )
    solver = SolverQuasiStatic(model, settings)
    state, report = solver.solve(model.state())
    x = state.positions.numpy()[0]
    phi, _ = solver.contact_field(x)
    phi[fixed] = 1.0
    force = 2.0 * weight * np.minimum(phi, 0.0)
    total = float(np.abs(force).sum())  # the contact normals are nearly vertical at the small contact
    depth = DEPTH - float(max(0.0, -phi.min()))  # the penalty lets the sphere sink in a little
    e_star = young / (1.0 - poisson**2)
    top = np.isclose(nodes[:, 2], HEIGHT)
    touching = top & (phi < 0.0)
    radius = float(np.max(np.hypot(nodes[touching, 0], nodes[touching, 1]))) if touching.any() else 0.0
    # The first top node outside the contact bounds the discrete radius from above.
    r_top = np.hypot(nodes[top, 0], nodes[top, 1])
    outside = r_top[(~touching[top]) & (r_top > radius)]
    radius_mid = 0.5 * (radius + outside.min()) if outside.size else radius
    return {
        "cells": cells,
        "size_mm": size,
        "tets": int(len(tets)),
        "poisson": poisson,
        "status": report.status[0].value,
        "relative_residual": float(report.relative_residual[0]),
        "force_N": total,
        "hertz_force_N": float(4.0 / 3.0 * e_star * np.sqrt(RADIUS) * depth**1.5),
        "contact_radius_mm": radius_mid,
        "hertz_radius_mm": float(np.sqrt(RADIUS * depth)),
        "depth_mm": depth,
        "time_s": report.time_s,
    }
