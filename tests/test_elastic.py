"""Linear elasticity kernels: an independent NumPy assembly, energy-force consistency, patch test."""

import numpy as np
import pytest
import warp as wp
from conftest import devices
from meshes import box_mesh, plane_face

from warpmask.geometry.tetmesh import tet_volumes
from warpmask.sim.material import ElasticHessian, Material
from warpmask.sim.model import tet_mesh_model
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings, SolveStatus

E, NU = 1.11, 0.45


def assemble_stiffness(nodes, tets, young, poisson):
    """Global stiffness (3N, 3N) from the textbook B^T D B per tet (Voigt notation)."""
    mu = young / (2 * (1 + poisson))
    lam = young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    d = np.zeros((6, 6))
    d[:3, :3] = lam
    d[:3, :3] += 2 * mu * np.eye(3)
    d[3:, 3:] = mu * np.eye(3)
    k = np.zeros((3 * len(nodes), 3 * len(nodes)))
    for t in tets:
        m = np.ones((4, 4))
        m[:, 1:] = nodes[t]
        grads = np.linalg.inv(m)[1:, :].T  # (4, 3): dN_a / dX
        vol = abs(np.linalg.det(m)) / 6.0
        b = np.zeros((6, 12))
        for a in range(4):
            gx, gy, gz = grads[a]
            c = 3 * a
            b[0, c], b[1, c + 1], b[2, c + 2] = gx, gy, gz
            b[3, c + 1], b[3, c + 2] = gz, gy
            b[4, c], b[4, c + 2] = gz, gx
            b[5, c], b[5, c + 1] = gy, gx
        idx = (3 * t[:, None] + np.arange(3)[None, :]).ravel()
        k[np.ix_(idx, idx)] += vol * b.T @ d @ b
    return k


def _model(nodes, tets, fixed, device="cpu", young=E, poisson=NU):
    return tet_mesh_model(
        nodes, tets, fixed, plane_face(-500.0), material=Material(young=young, poisson=poisson), device=device
    )


@pytest.mark.parametrize("device", devices())
def test_forces_match_an_independent_assembly(device):
    rng = np.random.default_rng(0)
    nodes, tets = box_mesh((6.0, 5.0, 4.0), (2, 2, 1))
    nodes = nodes + rng.uniform(-0.4, 0.4, nodes.shape)  # a distorted, still valid, mesh
    assert tet_volumes(nodes, tets).min() > 0
    model = _model(nodes, tets, np.zeros(len(nodes), bool), device)
    solver = SolverQuasiStatic(model)
    k = assemble_stiffness(nodes, tets, E, NU)
    u = rng.normal(size=nodes.shape) * 0.1
    x = wp.array((nodes + u)[None], dtype=wp.vec3d, device=device)
    f, energy = solver.elastic_forces(x)
    assert np.allclose(f.numpy()[0].ravel(), -k @ u.ravel(), rtol=1e-10, atol=1e-12)
    assert np.isclose(energy.numpy()[0], 0.5 * u.ravel() @ k @ u.ravel(), rtol=1e-10)
    # The diagonal blocks of the preconditioner are K's.
    blocks = solver.elastic_block.numpy()[0]
    for i in range(len(nodes)):
        assert np.allclose(blocks[i], k[3 * i : 3 * i + 3, 3 * i : 3 * i + 3], rtol=1e-10, atol=1e-12)


def test_energy_and_forces_agree_by_finite_differences():
    rng = np.random.default_rng(1)
    nodes, tets = box_mesh((4.0, 4.0, 3.0), (2, 2, 2))
    model = _model(nodes, tets, np.zeros(len(nodes), bool))
    solver = SolverQuasiStatic(model)
    u = rng.normal(size=nodes.shape) * 0.05
    direction = rng.normal(size=nodes.shape)

    def energy(v):
        return solver.elastic_forces(wp.array((nodes + v)[None], dtype=wp.vec3d))[1].numpy()[0]

    f, _ = solver.elastic_forces(wp.array((nodes + u)[None], dtype=wp.vec3d))
    h = 1e-6
    fd = (energy(u + h * direction) - energy(u - h * direction)) / (2 * h)
    assert np.isclose(fd, -np.sum(f.numpy()[0] * direction), rtol=1e-7)
    # Rigid translations cost nothing.
    assert abs(energy(np.broadcast_to([0.3, -0.2, 0.1], nodes.shape))) < 1e-20


@pytest.mark.parametrize("poisson", [0.3, 0.49])
def test_patch_test_reproduces_a_uniform_strain(poisson):
    nodes, tets = box_mesh((10.0, 8.0, 6.0), (4, 4, 3), grading=lambda t: t**1.3)
    lo, hi = nodes.min(axis=0), nodes.max(axis=0)
    boundary = np.any((nodes <= lo + 1e-9) | (nodes >= hi - 1e-9), axis=1)
    grad_u = np.array([[0.02, 0.005, -0.01], [0.0, -0.015, 0.004], [0.003, 0.01, 0.025]])
    exact = nodes + nodes @ grad_u.T + np.array([0.1, -0.2, 0.05])
    model = _model(nodes, tets, boundary, poisson=poisson)
    start = np.where(boundary[:, None], exact, nodes)  # the boundary nodes carry the prescribed field
    solver = SolverQuasiStatic(
        model, SolverSettings(newton_iterations=10, tolerance=1e-12, cg_tolerance=1e-14, cg_iterations=2000)
    )
    state, report = solver.solve(type(model.state())(positions=wp.array(start[None], dtype=wp.vec3d)))
    assert report.status == [SolveStatus.NO_CONTACT]
    assert (~boundary).sum() > 10
    assert np.abs(state.positions.numpy()[0] - exact).max() < 1e-9


def _neo_solver(nodes, tets, poisson=0.45):
    from warpmask.sim.material import MaterialModel

    model = tet_mesh_model(
        nodes,
        tets,
        np.zeros(len(nodes), bool),
        plane_face(-500.0),
        material=Material(young=E, poisson=poisson, model=MaterialModel.NEO_HOOKEAN),
    )
    return SolverQuasiStatic(model, SolverSettings(hessian=ElasticHessian.EXACT))


def test_neo_hookean_forces_and_hessian_by_finite_differences():
    rng = np.random.default_rng(3)
    nodes, tets = box_mesh((4.0, 4.0, 3.0), (2, 2, 2))
    solver = _neo_solver(nodes, tets)
    x = nodes + rng.normal(size=nodes.shape) * 0.3  # finite strain
    v = rng.normal(size=nodes.shape)

    def forces(y):
        f, e = solver.elastic_forces(wp.array(y[None], dtype=wp.vec3d))
        return f.numpy()[0], e.numpy()[0]

    f0, _ = forces(x)
    h = 1e-6
    fd_energy = (forces(x + h * v)[1] - forces(x - h * v)[1]) / (2 * h)
    assert np.isclose(fd_energy, -np.sum(f0 * v), rtol=1e-6)
    fd_force = (forces(x + h * v)[0] - forces(x - h * v)[0]) / (2 * h)
    hv = solver._minus_hessian(wp.array(x[None], dtype=wp.vec3d), wp.array(v[None], dtype=wp.vec3d)).numpy()[0]
    assert np.allclose(hv, fd_force, rtol=1e-5, atol=1e-7)


def test_neo_hookean_agrees_with_linear_at_small_strain():
    rng = np.random.default_rng(4)
    nodes, tets = box_mesh((4.0, 4.0, 3.0), (2, 2, 2))
    u = rng.normal(size=nodes.shape) * 1e-5
    neo = _neo_solver(nodes, tets).elastic_forces(wp.array((nodes + u)[None], dtype=wp.vec3d))[0].numpy()[0]
    lin = -(assemble_stiffness(nodes, tets, E, 0.45) @ u.ravel()).reshape(-1, 3)
    assert np.abs(neo - lin).max() < 1e-3 * np.abs(lin).max()
