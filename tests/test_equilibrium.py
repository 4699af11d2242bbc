"""The fit against an independent solve: SciPy sparse direct Newton on the same energy."""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from conftest import shared_landmarks
from test_elastic import assemble_stiffness

from tools.common import nrmse
from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import load_face
from warpmask.geometry.sweep import ShellResolution
from warpmask.geometry.templates import TemplateKind, place_template
from warpmask.sim.material import Material
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings, SolveStatus


def independent_equilibrium(nodes, tets, fixed, young, poisson, weight, field, iterations=60):
    """Newton with sparse direct solves (SciPy) on 1/2 u^T K u + w sum_free min(phi, 0)^2."""
    k = sp.csr_matrix(assemble_stiffness(nodes, tets, young, poisson))
    free = np.repeat(~fixed, 3)
    kff = k[free][:, free]
    x = nodes.copy()

    def energy_and_gradient(x):
        u = (x - nodes).ravel()
        phi, grad = field(x)
        phi = np.where(fixed, 1.0, phi)
        pen = np.minimum(phi, 0.0)
        e = 0.5 * u @ (k @ u) + weight * np.sum(pen**2)
        g = k @ u + (2.0 * weight * pen[:, None] * grad).ravel()
        return e, g, pen, grad

    for _ in range(iterations):
        e, g, pen, grad = energy_and_gradient(x)
        active = pen < 0.0
        blocks = 2.0 * weight * np.einsum("ni,nj->nij", grad * active[:, None], grad)
        c = sp.block_diag(list(blocks), format="csr")
        step = np.zeros(x.size)
        step[free] = spla.spsolve((kff + c[free][:, free]).tocsc(), -g[free])
        a = 1.0
        while a > 1e-6:
            e_new, *_ = energy_and_gradient(x + a * step.reshape(-1, 3))
            if e_new <= e + 1e-4 * a * (g @ step):
                break
            a *= 0.5
        x = x + a * step.reshape(-1, 3)
        contact = np.linalg.norm(2.0 * weight * pen)
        if np.linalg.norm(g[free]) <= 1e-11 * contact:
            break
    u = (x - nodes).ravel()
    return x, -(k @ u).reshape(-1, 3)


def test_fit_matches_a_converged_sparse_direct_solve(faces_dir):
    name = "ict_mean_neutral"
    landmarks = shared_landmarks(faces_dir, name)
    face = load_face(faces_dir / f"{name}.ply")
    design = place_template(TemplateKind.FULL_FACE, FaceQuery(face, "cpu"), landmarks)
    builder = ModelBuilder()
    builder.add_cushion(design, builder.add_face(face))
    res = ShellResolution(n_u=7, n_t=30, n_h=2)
    model = builder.finalize(resolution=res, material=Material(young=1.11, poisson=0.49), device="cpu")
    solver = SolverQuasiStatic(model, SolverSettings(tolerance=1e-8))
    state, report = solver.solve(model.state())
    assert report.status == [SolveStatus.CONVERGED], report.to_mapping()
    ours = state.positions.numpy()[0]
    forces_ours = solver.elastic_forces(state.positions)[0].numpy()[0]

    nodes = model.rest_numpy(0)
    fixed = model.topology.fixed
    ref, forces_ref = independent_equilibrium(
        nodes, model.topology.tets, fixed, 1.11, 0.49, solver.settings.contact_weight, lambda x: solver.contact_field(x)
    )
    disp_ours = np.linalg.norm(ours - nodes, axis=1)
    disp_ref = np.linalg.norm(ref - nodes, axis=1)
    surface = model.topology.surface_grid[:, 1:].ravel()
    f_ours = np.linalg.norm(forces_ours[surface], axis=1)
    f_ref = np.linalg.norm(forces_ref[surface], axis=1)
    assert disp_ref.max() > 1.0 and f_ref.max() > 0.1  # a real deformation, real contact
    assert nrmse(disp_ours, disp_ref) < 1e-3
    assert nrmse(f_ours, f_ref) < 1e-3
    assert np.abs(ours - ref).max() < 1e-3  # [mm]
