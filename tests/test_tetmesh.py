"""Tetrahedral shell: positive volumes, conformity, closed boundary, named node sets."""

import numpy as np
import pytest
import trimesh
from designs import oval_design

from warpmask.geometry.cushion import ProfileParam
from warpmask.geometry.sweep import ShellResolution, SweptSurface
from warpmask.geometry.tetmesh import ShellGeometryError, build_topology, checked_topology, face_usage, tet_volumes


@pytest.fixture(scope="module", params=[(11, 50, 2), (5, 12, 3)])
def shell(request):
    res = ShellResolution(n_u=request.param[0], n_t=request.param[1], n_h=request.param[2])
    design = oval_design(seed=11)
    nodes, _, _ = SweptSurface.for_design(design, res, "cpu").evaluate_design(design)
    return res, nodes, checked_topology(nodes, build_topology(res))


def test_counts_and_named_sets(shell):
    res, nodes, topo = shell
    cells = (res.n_u - 1) * res.n_t * (res.n_h - 1)
    assert topo.tets.shape == (5 * cells, 4)
    assert nodes.shape == (res.n_u * res.n_t * res.n_h, 3)
    assert topo.fixed.sum() == res.n_t * res.n_h
    assert (topo.node_ijk[topo.fixed, 0] == 0).all()
    assert topo.contact_faces.shape == (2 * (res.n_u - 1) * res.n_t, 3)
    assert (topo.node_ijk[topo.contact_faces, 2] == 0).all()
    assert topo.surface_grid.shape == (res.n_t, res.n_u)
    ijk = topo.node_ijk[topo.surface_grid]
    assert (ijk[..., 2] == 0).all() and (ijk[..., 0] == np.arange(res.n_u)).all()
    assert (ijk[..., 1] == np.arange(res.n_t)[:, None]).all()
    assert len(np.unique(topo.tets, axis=0)) == topo.tet_count


def test_every_rest_volume_positive(shell):
    _, nodes, topo = shell
    assert tet_volumes(nodes, topo.tets).min() > 0.0


def test_conforming_every_interior_triangle_shared_by_two_tets(shell):
    res, _, topo = shell
    usage = face_usage(topo.tets)
    assert set(np.unique(usage)) == {1, 2}
    boundary_quads = 2 * (res.n_u - 1) * res.n_t + 2 * res.n_t * (res.n_h - 1)
    assert (usage == 1).sum() == 2 * boundary_quads  # only the shell's outer faces are used once


def test_boundary_is_closed_watertight_and_outward(shell):
    _, nodes, topo = shell
    mesh = trimesh.Trimesh(nodes, topo.boundary_faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert np.isclose(mesh.volume, tet_volumes(nodes, topo.tets).sum(), rtol=1e-9)
    assert mesh.volume > 0.0  # outward orientation
    assert mesh.euler_number == 0  # the shell is a closed band: a torus


def test_inverted_rest_shell_names_the_worst_tet():
    design = oval_design()
    # The flap folds back under the wall: the shell turns inside out near the free edge.
    design.key_profiles[:, ProfileParam.FLAP_END_X] = 6.0
    design.key_profiles[:, ProfileParam.FLAP_END_Y] = 0.5
    res = ShellResolution()
    nodes, _, _ = SweptSurface.for_design(design, res, "cpu").evaluate_design(design, sweeps=0)
    with pytest.raises(ShellGeometryError, match=r"worst is tet \d+ \(cell i=\d+, j=\d+, k=0\)"):
        checked_topology(nodes, build_topology(res), name="folded")


def test_resolution_rules():
    with pytest.raises(ValueError, match="odd"):
        ShellResolution(n_u=10)
    with pytest.raises(ValueError, match="even"):
        ShellResolution(n_t=51)
    with pytest.raises(ValueError, match="n_h"):
        ShellResolution(n_h=1)
