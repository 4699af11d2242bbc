"""The projected Neo-Hookean Hessian H+ against an independent NumPy assembly: per tet, dP/dF by
central differences of the first Piola stress, its negative eigenvalues clamped at 0 with
``numpy.linalg.eigh``, mapped to the tet's 12 unknowns by the shape gradients and assembled."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from meshes import box_mesh, plane_face

from warpmask.sim.material import ElasticHessian, Material, MaterialModel
from warpmask.sim.model import tet_mesh_model
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings

E, NU = 1.11, 0.49
MU, LAM = E / (2 * (1 + NU)), E * NU / ((1 + NU) * (1 - 2 * NU))


def _piola(f):
    f_inv_t = np.linalg.inv(f).T
    return MU * (f - f_inv_t) + LAM * np.log(np.linalg.det(f)) * f_inv_t


def _reference_hessian(nodes, tets, x, project: bool):
    """The dense elastic Hessian (3N, 3N) [N/mm] at ``x``, each tet's dP/dF projected if ``project``."""
    n = len(nodes)
    out = np.zeros((3 * n, 3 * n))
    for tet in tets:
        dm = (nodes[tet[1:]] - nodes[tet[0]]).T
        inv_dm = np.linalg.inv(dm)
        volume = np.linalg.det(dm) / 6.0
        ds = (x[tet[1:]] - x[tet[0]]).T
        f = ds @ inv_dm
        dpdf = np.zeros((9, 9))  # d vec(P) / d vec(F), row-major vec
        h = 1e-6
        for k in range(9):
            df = np.zeros(9)
            df[k] = h
            dpdf[:, k] = ((_piola(f + df.reshape(3, 3)) - _piola(f - df.reshape(3, 3))) / (2 * h)).ravel()
        dpdf = 0.5 * (dpdf + dpdf.T)
        if project:
            w, q = np.linalg.eigh(dpdf)
            dpdf = (q * np.maximum(w, 0.0)) @ q.T
        grads = np.vstack([-inv_dm.sum(axis=0), inv_dm])  # (4, 3): g_a, rows of Dm^-1 and g_0
        b = np.zeros((9, 12))  # vec(F) from the tet's node positions: F_ij = sum_a x_a,i g_a,j
        for a in range(4):
            for i in range(3):
                for j in range(3):
                    b[3 * i + j, 3 * a + i] = grads[a, j]
        dofs = (3 * np.asarray(tet)[:, None] + np.arange(3)).ravel()
        out[np.ix_(dofs, dofs)] += volume * b.T @ dpdf @ b
    return out


def _warp_hessian(solver, x, kind):
    """The dense elastic Hessian assembled column by column from the solver's -H v kernel."""
    n = len(x)
    xw = wp.array(x[None], dtype=wp.vec3d, device="cpu")
    out = np.zeros((3 * n, 3 * n))
    for k in range(3 * n):
        e = np.zeros((n, 3))
        e.flat[k] = 1.0
        out[:, k] = -solver._minus_hessian(xw, wp.array(e[None], dtype=wp.vec3d, device="cpu"), kind).numpy()[0].ravel()
    return out


@pytest.fixture(scope="module")
def block():
    nodes, tets = box_mesh((4.0, 4.0, 3.0), (2, 1, 1))
    model = tet_mesh_model(
        nodes,
        tets,
        np.zeros(len(nodes), bool),
        plane_face(-500.0),
        material=Material(young=E, poisson=NU, model=MaterialModel.NEO_HOOKEAN),
    )
    return nodes, tets, SolverQuasiStatic(model, SolverSettings())


def _twisted(nodes, rng):
    """A finite, non-uniform deformation that compresses and shears: H has negative eigenvalues."""
    x = nodes.copy()
    x[:, 2] *= 0.8
    angle = 0.6 * x[:, 2] / 3.0
    c, s = np.cos(angle), np.sin(angle)
    x[:, 0], x[:, 1] = c * nodes[:, 0] - s * nodes[:, 1], s * nodes[:, 0] + c * nodes[:, 1]
    return x + 0.15 * rng.normal(size=x.shape)


def test_the_projected_hessian_matches_the_numpy_projection_where_the_exact_one_is_indefinite(block):
    nodes, tets, solver = block
    x = _twisted(nodes, np.random.default_rng(5))
    exact = _reference_hessian(nodes, tets, x, project=False)
    assert np.linalg.eigvalsh(exact).min() < -1e-3 * np.abs(exact).max()  # a case the projection changes
    np.testing.assert_allclose(_warp_hessian(solver, x, ElasticHessian.EXACT), exact, atol=1e-6 * np.abs(exact).max())
    projected = _reference_hessian(nodes, tets, x, project=True)
    got = _warp_hessian(solver, x, ElasticHessian.PROJECTED)
    np.testing.assert_allclose(got, projected, atol=1e-6 * np.abs(projected).max())
    assert np.linalg.eigvalsh(0.5 * (got + got.T)).min() > -1e-9 * np.abs(got).max()


def test_the_projected_hessian_is_the_exact_one_under_a_rotated_stretch(block):
    # F = R diag(1.02, 1.01, 1.005): every eigenvalue of dP/dF is positive (a small stretch: a larger
    # one at nu = 0.49 makes the symmetric shear modes negative), so nothing is clamped;
    # the rotation checks that the SVD's rotations are undone.
    nodes, tets, solver = block
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(0.7) * k + (1 - np.cos(0.7)) * k @ k
    x = nodes @ (rotation @ np.diag([1.02, 1.01, 1.005])).T
    exact = _warp_hessian(solver, x, ElasticHessian.EXACT)
    np.testing.assert_allclose(
        _warp_hessian(solver, x, ElasticHessian.PROJECTED), exact, atol=1e-10 * np.abs(exact).max()
    )


def test_the_neo_hookean_fit_of_the_default_cushion_converges_on_the_projected_hessian():
    # The default cushion at a small resolution: Newton on the rest stiffness K crawls (K resists the
    # flap's turning), on the exact Hessian it leaves the basin; on H+ it reaches the tolerance, and
    # exact Newton started there stays (a true equilibrium, not a stall of the projected steps).
    from dataclasses import replace

    from warpmask.commands.placement import setup_scene
    from warpmask.geometry.sweep import ShellResolution
    from warpmask.io.scene import load_scene
    from warpmask.sim.solver import SolveStatus

    scene = replace(load_scene("default"), resolution=ShellResolution(n_u=7, n_t=24, n_h=2))
    model = setup_scene(replace(scene, material=replace(scene.material, model=MaterialModel.NEO_HOOKEAN))).model
    state, report = SolverQuasiStatic(model, SolverSettings()).solve(model.state())
    assert report.status == [SolveStatus.CONVERGED] and report.relative_residual[0] <= 1e-6
    assert report.newton_iterations < 80
    exact = SolverQuasiStatic(model, SolverSettings(hessian=ElasticHessian.EXACT, tolerance=1e-9))
    again, check = exact.solve(state)
    assert check.status == [SolveStatus.CONVERGED] and check.newton_iterations <= 6
    assert np.abs(again.positions.numpy() - state.positions.numpy()).max() < 1e-4  # [mm]


def test_the_band_of_the_projected_hessian_solves_the_newton_step_exactly():
    # The swept shell's H+ + C factored as a band (assembled by kernels/band_solve.py) against a
    # dense solve of the NumPy projection above plus the contact blocks, on the free unknowns.
    from dataclasses import replace

    from warpmask.commands.placement import setup_scene
    from warpmask.geometry.sweep import ShellResolution
    from warpmask.io.scene import load_scene
    from warpmask.kernels import pcg as pcg_kernels

    scene = replace(load_scene("default"), resolution=ShellResolution(n_u=7, n_t=12, n_h=2))
    linear = setup_scene(scene).model
    model = setup_scene(replace(scene, material=replace(scene.material, model=MaterialModel.NEO_HOOKEAN))).model
    rest, fitted = model.rest_numpy(0), SolverQuasiStatic(linear).solve(linear.state())[0].positions.numpy()[0]
    x = 0.5 * (rest + fitted)  # compressed, turning and touching: H+ is neither K nor H
    solver = SolverQuasiStatic(model, SolverSettings())
    assert solver.band is not None
    xw = wp.array(x[None], dtype=wp.vec3d, device="cpu")
    g, block = solver.gradient(xw)[:2]
    r = wp.zeros_like(g)
    wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[model.fixed, g], outputs=[r], device="cpu")
    step, iterations, _ = solver._cg(xw, r, block, 100, 1e-10, band=True)
    assert iterations == 0  # the band's exact solve, no PCG iteration
    dense = _reference_hessian(rest, model.topology.tets, x, project=True)
    for i, c in enumerate(block.numpy()[0]):
        dense[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] += c
    free = (3 * np.flatnonzero(~model.topology.fixed)[:, None] + np.arange(3)).ravel()
    expected = np.linalg.solve(dense[np.ix_(free, free)], r.numpy()[0].ravel()[free])
    got = step.numpy()[0].ravel()[free]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6 * np.abs(expected).max())
