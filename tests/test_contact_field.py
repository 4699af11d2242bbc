"""The contact field (the face's distance sampled on a grid, interpolated tricubically) against
the exact point-triangle distance of the scan, computed independently in NumPy
(tests/distance_reference.py: no wp.Mesh, no grid), at the nodes of a fit near the skin.

The solver reports its penetration on the interpolant, so this bound is also how far the reported
penetration can be from the scan's own (the least of two fields differs by at most their largest
difference); and the error falls as the grid refines.
"""

from dataclasses import replace

import numpy as np
import pytest
from distance_reference import near_triangles, unsigned_distance

from warpmask.commands.fit import solver_settings
from warpmask.commands.placement import setup_scene
from warpmask.geometry.sweep import ShellResolution
from warpmask.io.scene import load_scene
from warpmask.sim.solver import SolverQuasiStatic


@pytest.fixture(scope="module")
def errors():
    """Per grid spacing [mm]: the interpolant's error [mm] at the fit's nodes within 0.5 mm of
    the skin."""
    scene = replace(load_scene("default"), resolution=ShellResolution(n_u=7, n_t=30, n_h=2))
    setup = setup_scene(scene, device="cpu")
    face, free = setup.face, ~setup.model.topology.fixed
    out = {}
    for spacing in (1.0, 0.5):
        solver = SolverQuasiStatic(setup.model, replace(solver_settings(scene.solver), grid_spacing=spacing))
        x = solver.solve(setup.model.state())[0].positions.numpy()[0]
        phi, _ = solver.contact_field(x)
        near = np.flatnonzero((phi < 0.5) & free)
        # A node within 0.5 mm of the skin has a vertex within 0.5 mm plus an edge of the face.
        edge = np.linalg.norm(face.vertices[face.triangles[:, 0]] - face.vertices[face.triangles[:, 1]], axis=1).max()
        distance = unsigned_distance(
            x[near], face.vertices, near_triangles(x[near], face.vertices, face.triangles, 1.0 + 2 * edge)
        )
        exact = np.where(phi[near] < 0.0, -distance, distance)  # the side: the interpolant's (|phi| << h)
        out[spacing] = np.abs(phi[near] - exact)
    return out


def test_the_interpolant_is_within_five_percent_of_its_spacing_of_the_scan_s_distance(errors):
    for spacing, error in errors.items():
        assert error.size > 20  # nodes in contact or about to be
        assert error.max() < 0.05 * spacing, (spacing, error.max())


def test_the_interpolant_s_error_falls_as_the_grid_refines(errors):
    coarse, fine = errors[1.0], errors[0.5]
    assert fine.mean() < 0.5 * coarse.mean(), (coarse.mean(), fine.mean())
