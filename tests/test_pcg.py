"""The in-place PCG (warpmask.sim.pcg) against the allocating PCG a tape records (the band solve
of a swept shell: tests/test_band.py).

The two PCGs share no kernel of the iteration's update (the in-place one fuses step,
preconditioner and dot product), so a wrong fused kernel, a stale graph buffer or a wrong r.z
ping-pong would show up as a different step.
"""

import numpy as np
import pytest
import warp as wp
from meshes import box_mesh, plane_face

from warpmask.kernels import pcg as pcg_kernels
from warpmask.sim.material import ElasticHessian, Material, MaterialModel
from warpmask.sim.model import tet_mesh_model
from warpmask.sim.pcg import CHUNK
from warpmask.sim.solver import SolveMode, SolverQuasiStatic, SolverSettings


def _pressed_box(material=Material()):
    """A 10 x 10 x 5 mm box on its base pressed 0.5 mm by a plane: the model and its rest nodes."""
    nodes, tets = box_mesh((10.0, 10.0, 5.0), (4, 4, 2))
    model = tet_mesh_model(
        nodes, tets, np.isclose(nodes[:, 2], 0.0), plane_face(4.5, up=False), material=material, device="cpu"
    )
    return model, nodes


def _step(solver, x, iterations, tolerance, *, taped, scale=None):
    g, block, _, _, _ = solver.gradient(x)
    r = wp.zeros_like(g)
    wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[solver.model.fixed, g], outputs=[r], device="cpu")
    solver.requires_grad = taped
    try:
        step, done, scale = solver._cg(x, r, block, iterations, tolerance, scale)
    finally:
        solver.requires_grad = False
    return step.numpy(), done, scale, (r, block)


@pytest.mark.parametrize("graphs", [True, False])
@pytest.mark.parametrize("tolerance", [1e-8, None])
def test_in_place_pcg_equals_the_taped_pcg(graphs, tolerance):
    model, nodes = _pressed_box()
    solver = SolverQuasiStatic(model, SolverSettings(cuda_graphs=graphs))
    rng = np.random.default_rng(3)
    iterations = 4 * CHUNK + 7  # full chunks (captured after the first) and a remainder
    for trial in range(3):  # the second and third calls replay the graph on new inputs
        x = nodes + rng.normal(scale=0.05, size=nodes.shape)
        x[:, 2] = np.minimum(x[:, 2], 4.5 + 0.3 * trial)
        xw = solver.pin(wp.array(x[None], dtype=wp.vec3d, device="cpu"))
        ref, done_ref, _, _ = _step(solver, xw, iterations, tolerance, taped=True)
        got, done, _, _ = _step(solver, xw, iterations, tolerance, taped=False)
        assert done == done_ref
        assert np.abs(ref).max() > 1e-6
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_in_place_pcg_solves_the_newton_system_and_follows_a_new_rest_shape():
    model, nodes = _pressed_box()
    solver = SolverQuasiStatic(model)
    x = nodes.copy()
    x[:, 2] = np.minimum(x[:, 2], 4.6)
    xw = solver.pin(wp.array(x[None], dtype=wp.vec3d, device="cpu"))
    for _ in range(2):
        step, done, _, (r, block) = _step(solver, xw, 2000, 1e-10, taped=False)
        hp = wp.zeros_like(r)
        sw = wp.array(step, dtype=wp.vec3d, device="cpu")
        wp.launch(
            pcg_kernels.hessian_apply_kernel,
            dim=r.shape,
            inputs=[model.fixed, sw, solver._minus_k(sw)[0], block],
            outputs=[hp],
            device="cpu",
        )
        rn = r.numpy()
        assert np.linalg.norm(hp.numpy() - rn) < 1e-8 * np.linalg.norm(rn)
        assert done < 2000
        # A stiffer box (a new rest shape, 10 % taller): the workspace must not keep the old one.
        taller = nodes * np.array([1.0, 1.0, 1.1])
        solver.set_rest(wp.array(taller[None], dtype=wp.vec3d, device="cpu"))
        ref, _, _, _ = _step(solver, xw, 2000, 1e-10, taped=True)
        got, _, _, _ = _step(solver, xw, 2000, 1e-10, taped=False)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_in_place_pcg_with_the_exact_neo_hookean_hessian():
    model, nodes = _pressed_box(Material(model=MaterialModel.NEO_HOOKEAN))
    solver = SolverQuasiStatic(model, SolverSettings(hessian=ElasticHessian.EXACT))
    x = nodes.copy()
    x[:, 2] = np.minimum(x[:, 2] * 0.97, 4.5)  # a compressed state: H(x) differs from K
    xw = solver.pin(wp.array(x[None], dtype=wp.vec3d, device="cpu"))
    ref, _, _, _ = _step(solver, xw, 3 * CHUNK, None, taped=True)
    got, _, scale, _ = _step(solver, xw, 3 * CHUNK, None, taped=False)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    # A later Newton step of a fixed solve passes the first step's scale back.
    ref2, _, _, _ = _step(solver, xw, CHUNK + 3, None, taped=True, scale=wp.clone(scale))
    got2, _, _, _ = _step(solver, xw, CHUNK + 3, None, taped=False, scale=scale)
    np.testing.assert_allclose(got2, ref2, rtol=0, atol=1e-12 * np.abs(ref2).max())


def test_a_whole_fixed_solve_captured_as_one_graph_replays_to_the_same_positions():
    # Inside the caller's capture the in-place PCG launches into that graph (no nested capture).
    model, _ = _pressed_box()
    solver = SolverQuasiStatic(
        model, SolverSettings(mode=SolveMode.FIXED, newton_iterations=3, cg_iterations=2 * CHUNK + 5)
    )
    x0 = model.state().positions
    reference = solver.iterate_fixed(x0).numpy()
    with wp.ScopedCapture(device="cpu") as capture:
        out = solver.iterate_fixed(x0)
    wp.capture_launch(capture.graph)
    assert np.abs(reference - model.rest_numpy(0)).max() > 0.1  # the box was pressed
    np.testing.assert_array_equal(out.numpy(), reference)


def _cushions_at_two_depths(which):
    """The coarse default cushion on the headform and on the headform moved 1.5 mm toward it
    (pressed deeper), one design per entry of ``which`` (0: as placed, 1: deeper)."""
    from design_scenes import coarse_setup

    from warpmask.sim.model import ModelBuilder

    setup = coarse_setup()
    faces = [setup.face, setup.face.translated(np.array([0.0, 0.0, 1.5]))]
    builder = ModelBuilder()
    for f in which:
        builder.add_cushion(setup.design, builder.add_face(faces[f]))
    return builder.finalize(resolution=setup.scene.resolution, material=setup.scene.material, device="cpu")


def test_a_batch_design_takes_the_steps_it_takes_alone():
    """In a batch, a design whose PCG has converged stops iterating (its kernels return): its
    step equals the one it gets solved alone, where without the stop it would go on iterating
    with the slowest design of the batch.  A design left out gets a zero step."""

    def steps(m, **kw):
        solver = SolverQuasiStatic(m)
        x = solver.pin(m.state().positions)
        g, block, _, _, _ = solver.gradient(x)
        r = wp.zeros_like(g)
        wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[m.fixed, g], outputs=[r], device="cpu")
        step, done, _ = solver._cg(x, r, block, 2000, 1e-6, **kw)
        return step.numpy(), done

    batch, done = steps(_cushions_at_two_depths([0, 1]))
    alone = [steps(_cushions_at_two_depths([f])) for f in (0, 1)]
    assert alone[0][1] != alone[1][1]  # the two converge at different iterations
    assert done == max(a[1] for a in alone)
    for d, (step, _) in enumerate(alone):
        np.testing.assert_allclose(batch[d], step[0], rtol=0, atol=1e-12 * np.abs(step).max())
    left_out, _ = steps(_cushions_at_two_depths([0, 1]), active=np.array([True, False]))
    np.testing.assert_allclose(left_out[0], alone[0][0][0], rtol=0, atol=1e-12 * np.abs(alone[0][0]).max())
    assert not left_out[1].any()


def test_a_batch_solve_finds_each_design_s_own_equilibrium():
    """Every choice of the tolerance solve (inexact-Newton tolerance, curvature and exact contact
    blocks, line search, stop) is made per design: a batch's equilibria are the designs' own."""
    settings = SolverSettings(tolerance=1e-8)
    m = _cushions_at_two_depths([0, 1])
    state, report = SolverQuasiStatic(m, settings).solve(m.state())
    assert report.converged
    for d in (0, 1):
        single = _cushions_at_two_depths([d])
        alone, _ = SolverQuasiStatic(single, settings).solve(single.state())
        np.testing.assert_allclose(state.positions.numpy()[d], alone.positions.numpy()[0], rtol=0, atol=1e-9)
