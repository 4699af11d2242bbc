"""The exact band solve of a swept shell (warpmask.sim.band) against independent NumPy references.

K's band against a textbook assembly of the whole stiffness; the factor and solve kernels against
a dense LAPACK solve of a random periodic block band and of the assembled Newton matrix K + C at a
fit; Newton with the band against Newton with the block-Jacobi PCG (another linear solver, the
same equilibrium); a block that is not positive definite caught, not solved.
"""

import contextlib
from dataclasses import replace

import numpy as np
import pytest
import warp as wp
from test_elastic import assemble_stiffness

from warpmask.commands.placement import setup_scene
from warpmask.geometry.sweep import ShellResolution
from warpmask.io.scene import load_scene
from warpmask.kernels import pcg as pcg_kernels
from warpmask.kernels.band_solve import reduction_levels
from warpmask.sim.band import BandFactor, BandMethod, band_check, random_band, solve_band
from warpmask.sim.band_tape import TapedBand
from warpmask.sim.material import ElasticHessian, MaterialModel
from warpmask.sim.solver import Preconditioner, SolveMode, SolverQuasiStatic, SolverSettings

RES = ShellResolution(n_u=7, n_t=30, n_h=2)  # 6 x 2 free nodes a slice: 36 unknowns


@pytest.fixture(scope="module")
def shell():
    """The embedded default scene's cushion, coarsely meshed."""
    return setup_scene(replace(load_scene("default"), resolution=RES), device="cpu").model


def _dofs(nodes):
    return (3 * np.asarray(nodes)[:, None] + np.arange(3)[None, :]).ravel()


def test_band_blocks_are_those_of_an_independently_assembled_stiffness(shell):
    solver = SolverQuasiStatic(shell)
    band = BandFactor(solver, solver.band)
    k = assemble_stiffness(shell.rest_numpy(0), shell.topology.tets, shell.material.young, shell.material.poisson)
    nodes = solver.band.slice_nodes_np
    slices = nodes.shape[0]
    tol = 1e-10 * np.abs(k).max()
    diagonal, upper, seam = band.diagonal.numpy()[0], band.upper.numpy()[0], band.seam.numpy()[0]
    for j in range(slices):
        np.testing.assert_allclose(diagonal[j], k[np.ix_(_dofs(nodes[j]), _dofs(nodes[j]))], rtol=0, atol=tol)
        if j < slices - 1:
            np.testing.assert_allclose(upper[j], k[np.ix_(_dofs(nodes[j]), _dofs(nodes[j + 1]))], rtol=0, atol=tol)
        # A tet spans two neighbouring slices at most: K has nothing beyond the band.
        for far in range(j + 2, slices - (1 if j == 0 else 0)):
            assert np.abs(k[np.ix_(_dofs(nodes[j]), _dofs(nodes[far]))]).max() <= tol
    np.testing.assert_allclose(seam, k[np.ix_(_dofs(nodes[0]), _dofs(nodes[-1]))], rtol=0, atol=tol)
    assert np.abs(seam).max() > 1e-3 * np.abs(k).max()  # the shell closes: the seam couples
    # Every slice is a different set of free nodes, and together they are all the free nodes.
    assert np.array_equal(np.sort(nodes.ravel()), np.flatnonzero(~shell.topology.fixed))


@pytest.mark.parametrize("slices", [3, 8, 50])
def test_cyclic_reduction_takes_out_every_slice_once_and_keeps_slice_0_last(slices):
    taken = []
    for stride, count in reduction_levels(slices):
        assert count == len(range(0, slices, stride))  # the cycle left: the multiples of stride
        taken += [p * stride for p in range(1, count, 2)]
    assert sorted(taken) == list(range(1, slices))
    assert len(reduction_levels(slices)) == int(np.ceil(np.log2(slices)))


METHODS = [BandMethod.SERIAL, BandMethod.CYCLIC_REDUCTION]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("slices", [3, 4, 5, 6, 7, 9, 50])
def test_factor_and_solve_kernels_solve_a_random_periodic_band(slices, method):
    # 3 slices: every slice neighbours the seam; the smallest band the factor takes.  Odd and even
    # counts at each level of the cyclic reduction (5 -> 3 -> 2, 6 -> 3, 50 -> 25 -> 13 -> 7 -> 4).
    rng = np.random.default_rng(slices)
    dense, diagonal, upper, seam = random_band(rng, 2, slices, 6)
    rhs = rng.normal(size=(2, slices, 6, 1))
    x, finite = solve_band("cpu", diagonal, upper, seam, rhs, method=method)
    x = x.reshape(2, -1)
    expected = np.linalg.solve(dense, rhs.reshape(2, -1, 1))[..., 0]
    np.testing.assert_allclose(x, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    assert finite.tolist() == [1, 1]


@pytest.mark.parametrize("method", METHODS)
def test_a_band_that_is_not_positive_definite_is_flagged_and_a_stopped_design_left_alone(method):
    rng = np.random.default_rng(2)
    dense, diagonal, upper, seam = random_band(rng, 3, 5, 6, indefinite=(1,))
    assert np.linalg.eigvalsh(dense[1]).min() < 0 < np.linalg.eigvalsh(dense[0]).min()
    rhs = rng.normal(size=(3, 5, 6, 1))
    x, finite = solve_band("cpu", diagonal, upper, seam, rhs, running=[True, True, False], method=method)
    x = x.reshape(3, -1)
    assert finite.tolist() == [1, 0, 0]
    np.testing.assert_allclose(x[0], np.linalg.solve(dense[0], rhs[0].ravel()), rtol=0, atol=1e-12)
    assert not x[2].any()  # a design that is not running is not solved


def _newton_system(solver, x):
    g, block, _, _, _ = solver.gradient(x)
    r = wp.zeros_like(g)
    wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[solver.model.fixed, g], outputs=[r], device="cpu")
    return r, block


def _dense_newton_matrix(model, block):
    """K + C on the free unknowns, assembled from the textbook stiffness and the contact blocks."""
    k = assemble_stiffness(model.rest_numpy(0), model.topology.tets, model.material.young, model.material.poisson)
    for i, c in enumerate(block.numpy()[0]):
        k[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] += c
    free = _dofs(np.flatnonzero(~model.topology.fixed))
    return k[np.ix_(free, free)], free


@pytest.mark.parametrize("method", METHODS)
def test_the_band_solve_of_the_newton_system_is_the_dense_solve_of_the_assembled_matrix(shell, method):
    solver = SolverQuasiStatic(shell, SolverSettings(band_method=method))
    assert solver.band is not None
    x = solver.solve(shell.state())[0].positions  # at the fit: contact blocks on the ridge
    r, block = _newton_system(solver, x)
    before = solver._workspace.band_solves
    step, iterations, _ = solver._cg(x, r, block, 400, 1e-6, band=True)
    assert iterations == 0 and solver._workspace.band_solves == before + 1
    matrix, free = _dense_newton_matrix(shell, block)
    assert np.abs(block.numpy()).max() > 1.0  # contact blocks take part
    expected = np.linalg.solve(matrix, r.numpy()[0].ravel()[free])
    got = step.numpy()[0].ravel()
    assert np.linalg.norm(got[free] - expected) <= 1e-10 * np.linalg.norm(expected)
    assert not np.delete(got, free).any()  # the fixed nodes do not move


@pytest.mark.parametrize("method", METHODS)
def test_newton_with_the_band_reaches_the_equilibrium_of_newton_with_the_pcg(shell, method):
    tolerance = 1e-8
    band = SolverQuasiStatic(shell, SolverSettings(tolerance=tolerance, band_method=method))
    pcg = SolverQuasiStatic(shell, SolverSettings(tolerance=tolerance, preconditioner=Preconditioner.BLOCK_JACOBI))
    assert band.band is not None and pcg.band is None
    (xb, rb), (xp, rp) = band.solve(shell.state()), pcg.solve(shell.state())
    assert rb.converged and rp.converged
    assert rb.cg_iterations == 0 and rb.band_solves == rb.newton_iterations > 0
    assert rp.band_solves == 0 and rp.cg_iterations > 0
    # Both residuals are below 1e-8 of the contact force; the stiffness turns that into a distance.
    moved = np.abs(xp.positions.numpy() - shell.rest_numpy(0)[None]).max()
    assert moved > 0.5
    np.testing.assert_allclose(xb.positions.numpy(), xp.positions.numpy(), rtol=0, atol=1e-5)


def test_the_band_preconditions_the_pcg_of_the_exact_neo_hookean_hessian(shell):
    scene = replace(load_scene("default"), resolution=RES)
    scene = replace(scene, material=replace(scene.material, model=MaterialModel.NEO_HOOKEAN))
    neo = setup_scene(scene, device="cpu").model
    # Halfway to the linear fit: compressed (H(x) is not K) and touching (contact blocks).
    rest, fit = shell.rest_numpy(0), SolverQuasiStatic(shell).solve(shell.state())[0].positions.numpy()[0]
    x = wp.array((0.5 * (rest + fit))[None], dtype=wp.vec3d, device="cpu")
    counts, steps = {}, {}
    for preconditioner in (Preconditioner.BAND, Preconditioner.BLOCK_JACOBI):
        solver = SolverQuasiStatic(neo, SolverSettings(hessian=ElasticHessian.EXACT, preconditioner=preconditioner))
        r, block = _newton_system(solver, x)
        assert np.abs(block.numpy()).max() > 1.0
        step, counts[preconditioner], _ = solver._cg(x, r, block, 5000, 1e-10, band=True)
        steps[preconditioner] = step.numpy()
    reference = steps[Preconditioner.BLOCK_JACOBI]
    np.testing.assert_allclose(steps[Preconditioner.BAND], reference, rtol=0, atol=1e-7 * np.abs(reference).max())
    assert 0 < counts[Preconditioner.BAND] < counts[Preconditioner.BLOCK_JACOBI] / 4, counts


def test_auto_uses_the_band_where_it_fits_and_band_says_where_it_does_not(shell):
    assert SolverQuasiStatic(shell).band is not None
    assert SolverQuasiStatic(shell, SolverSettings(preconditioner=Preconditioner.BLOCK_JACOBI)).band is None
    scene = replace(load_scene("default"), resolution=ShellResolution(n_u=11, n_t=12, n_h=3))  # 90 unknowns
    large = setup_scene(scene, device="cpu").model
    assert SolverQuasiStatic(large).band is None
    with pytest.raises(ValueError, match="at most 64 unknowns a slice"):
        SolverQuasiStatic(large, SolverSettings(preconditioner=Preconditioner.BAND))


@pytest.mark.parametrize("method", METHODS)
def test_a_batch_band_solve_gives_each_design_its_own_step(shell, method):
    from warpmask.sim.model import ModelBuilder

    setup = setup_scene(replace(load_scene("default"), resolution=RES), device="cpu")
    faces = [setup.face, setup.face.translated(np.array([0.0, 0.0, 1.5]))]

    def steps(which, active=None):
        builder = ModelBuilder()
        for f in which:
            builder.add_cushion(setup.design, builder.add_face(faces[f]))
        m = builder.finalize(resolution=RES, material=setup.scene.material, device="cpu")
        solver = SolverQuasiStatic(m, SolverSettings(band_method=method))
        x = solver.pin(m.state().positions)
        r, block = _newton_system(solver, x)
        return solver._cg(x, r, block, 400, 1e-6, band=True, active=active)[0].numpy()

    batch = steps([0, 1])
    for d in (0, 1):
        alone = steps([d])[0]
        assert np.abs(alone).max() > 0.1
        np.testing.assert_allclose(batch[d], alone, rtol=0, atol=1e-12 * np.abs(alone).max())
    left_out = steps([0, 1], active=np.array([True, False]))
    np.testing.assert_allclose(left_out[0], batch[0], rtol=0, atol=1e-12 * np.abs(batch[0]).max())
    assert not left_out[1].any()


def test_the_band_check_passes_on_the_cpu_and_a_failing_check_falls_back_to_the_pcg(shell, monkeypatch):
    assert all(band_check("cpu", 36, method) is None for method in (BandMethod.SERIAL, BandMethod.CYCLIC_REDUCTION))
    import warpmask.sim.solver as solver_module

    monkeypatch.setattr(
        solver_module, "band_check", lambda device, unknowns, method, block_dim: "the band kernels failed on cpu: test"
    )
    with pytest.warns(RuntimeWarning, match="failed on cpu: test: the solver uses the block-Jacobi PCG"):
        assert SolverQuasiStatic(shell).band is None
    with pytest.raises(ValueError, match="preconditioner 'band': the band kernels failed on cpu: test"):
        SolverQuasiStatic(shell, SolverSettings(preconditioner=Preconditioner.BAND))


@pytest.mark.parametrize("method", METHODS)
def test_the_taped_band_solve_differentiates_x_equal_m_inverse_b_exactly(shell, method):
    """TapedBand's recorded backward pass against the dense derivative of x = M^-1 b: d/db of
    c.x is M^-1 c, and d/dC_n (the contact block of node n, added to K's diagonal) is
    -(M^-1 c)_n x_n^T; K's share reaches the rest positions (checked by central differences)."""
    rng = np.random.default_rng(7)
    solver = SolverQuasiStatic(shell, SolverSettings(band_method=method))
    n = shell.node_count
    free = np.flatnonzero(~shell.topology.fixed)
    blocks = np.zeros((1, n, 3, 3))
    a = rng.normal(size=(free.size, 3, 3))
    blocks[0, free] = 50.0 * (a @ a.transpose(0, 2, 1) + np.eye(3))  # symmetric, positive definite
    r_host = rng.normal(size=(1, n, 3))
    r_host[0, shell.topology.fixed] = 0.0
    c_host = rng.normal(size=(1, n, 3))

    def loss(rest_host, grad=False):
        rest = wp.array(rest_host, dtype=wp.vec3d, requires_grad=grad)
        block = wp.array(blocks, dtype=wp.mat33d, requires_grad=grad)
        r = wp.array(r_host, dtype=wp.vec3d, requires_grad=grad)
        c = wp.array(c_host, dtype=wp.vec3d)
        out = wp.zeros(1, dtype=wp.float64, requires_grad=grad)
        tape = wp.Tape() if grad else None
        with tape if grad else contextlib.nullcontext():
            solver.set_rest(rest, requires_grad=grad)
            p = TapedBand(solver, solver.band).solve(block, r, tape)
            wp.launch(pcg_kernels.dot_kernel, dim=p.shape, inputs=[c, p], outputs=[out])
        if grad:
            tape.backward(loss=out)
        return out.numpy()[0], p.numpy()[0], (rest, block, r)

    rest0 = shell.rest_numpy(0)[None]
    value, x, (rest, block, r) = loss(rest0, grad=True)
    # Dense M = K + C on the free nodes, assembled independently.
    k = assemble_stiffness(rest0[0], shell.topology.tets, shell.material.young, shell.material.poisson)
    dofs = _dofs(free)
    dense = k[np.ix_(dofs, dofs)].copy()
    for i, node in enumerate(free):
        dense[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] += blocks[0, node]
    np.testing.assert_allclose(x[free].ravel(), np.linalg.solve(dense, r_host[0, free].ravel()), rtol=1e-10)
    adjoint = np.linalg.solve(dense, c_host[0, free].ravel()).reshape(-1, 3)
    np.testing.assert_allclose(r.grad.numpy()[0, free], adjoint, rtol=1e-9, atol=1e-12 * np.abs(adjoint).max())
    expected_block = -adjoint[:, :, None] * x[free][:, None, :]
    got_block = block.grad.numpy()[0, free]
    np.testing.assert_allclose(got_block, expected_block, rtol=1e-9, atol=1e-12 * np.abs(expected_block).max())
    # Through K: central differences of c.x along a random move of the rest positions.
    move = rng.normal(size=rest0.shape)
    move[0, shell.topology.fixed] = 0.0
    h = 1e-4
    fd = (loss(rest0 + h * move)[0] - loss(rest0 - h * move)[0]) / (2 * h)
    taped = float(np.sum(rest.grad.numpy() * move))
    assert abs(fd) > 1e-6 * abs(value)  # the rest shape matters
    assert taped == pytest.approx(fd, rel=1e-6)


def test_a_fixed_solve_of_band_steps_reaches_the_tolerance_solve_s_equilibrium_from_rest(shell):
    """Fixed-iteration band steps (Gauss-Newton blocks, then the projected ones) from rest, where
    the cushion starts deep in the skin, land on the tolerance solve's equilibrium."""
    reference, report = SolverQuasiStatic(shell, SolverSettings(tolerance=1e-10)).solve(shell.state())
    assert report.converged
    fixed = SolverQuasiStatic(shell, SolverSettings(mode=SolveMode.FIXED, newton_iterations=30))
    state, fixed_report = fixed.solve(shell.state())
    assert fixed_report.band_solves == 30 and fixed_report.cg_iterations == 0
    assert fixed_report.relative_residual[0] < 1e-6, fixed_report.relative_residual
    distance = np.abs(state.positions.numpy() - reference.positions.numpy()).max()
    assert distance < 1e-4, distance


def test_a_fixed_neo_hookean_step_never_raises_the_energy_it_evaluates_at_every_trial():
    """The Neo-Hookean fixed-iteration solve picks its step from the energy evaluated at every
    trial point (no closed form along the step): taken one at a time from rest, its band steps
    (on K plus the contact blocks) lower the Neo-Hookean energy, and never raise it."""
    scene = replace(load_scene("default"), resolution=RES)
    scene = replace(scene, material=replace(scene.material, model=MaterialModel.NEO_HOOKEAN))
    neo = setup_scene(scene, device="cpu").model
    solver = SolverQuasiStatic(neo, SolverSettings(mode=SolveMode.FIXED, newton_iterations=1))
    x = neo.state().positions
    energies = [solver.report(x, 0, 0, 0.0).energy[0]]
    for _ in range(6):
        x = solver.iterate_fixed(x)
        energies.append(solver.report(x, 0, 0, 0.0).energy[0])
    assert all(b <= a for a, b in zip(energies, energies[1:])), energies
    assert energies[-1] < 0.5 * energies[0], energies
