"""Swept-surface kernels: frames, profile continuity, an independent reference, tape gradients."""

import numpy as np
import pytest
import warp as wp
from conftest import devices
from designs import oval_design
from sweep_reference import profile_derivative, shell_nodes

from warpmask.geometry.cushion import ProfileParam, profile_points
from warpmask.geometry.sweep import ShellResolution, SweptSurface, footprint_crossings

RES = ShellResolution(n_u=11, n_t=24, n_h=2)


@pytest.mark.parametrize("device", devices())
def test_nodes_match_independent_reference(device):
    design = oval_design(seed=1)
    surface = SweptSurface.for_design(design, RES, device)
    for sweeps in (0, 3):
        nodes, _, _ = surface.evaluate_design(design, sweeps=sweeps)
        ref = shell_nodes(design, RES.n_u, RES.n_t, RES.n_h, sweeps)
        assert np.abs(nodes - ref).max() < 1e-9  # float64 on ~60 mm coordinates


def test_frames_orthonormal_with_r2_equal_to_normal():
    design = oval_design(seed=2)
    design.normal = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    surface = SweptSurface.for_design(design, RES, "cpu")
    cp, kp = surface.design_arrays([design])
    out = surface.evaluate(cp, kp, np.array([2]))
    r3 = out.tangents.numpy()[0].astype(np.float64)
    n = design.normal
    r1 = np.cross(n, r3)
    assert np.allclose(np.linalg.norm(r3, axis=1), 1.0, atol=1e-12)
    assert np.abs(r3 @ n).max() < 1e-6  # r3 lies in the coronal plane, so R = [r1, n, r3] is orthonormal
    assert np.allclose(np.linalg.norm(r1, axis=1), 1.0, atol=1e-12)
    frame = np.stack([r1, np.broadcast_to(n, r1.shape), r3], axis=2)
    assert np.allclose(np.einsum("jab,jac->jbc", frame, frame), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(frame), 1.0, atol=1e-12)
    # Every profile row lies in its frame plane (spanned by r1 and n through q): no r3 component.
    nodes = out.nodes.numpy()[0].reshape(RES.n_h, RES.n_t, RES.n_u, 3)
    q = out.positions.numpy()[0]
    off = np.einsum("kjic,jc->kji", nodes - q[None, :, None, :], r3)
    assert np.abs(off).max() < 1e-4


def test_profile_is_g1_at_the_joint_and_hits_its_end_points():
    prm = oval_design(seed=3).key_profiles[4]
    eps = 1e-7
    left = profile_derivative(prm, np.array([0.5]))[0]
    right = profile_derivative(prm, np.array([0.5 + eps]))[0]
    # Both halves are tangent to -t(theta) at b0 (G1), with lengths 4 l_wall and 4 l_flap.
    t = np.array([np.cos(prm[ProfileParam.THETA]), np.sin(prm[ProfileParam.THETA])])
    assert np.allclose(left / np.linalg.norm(left), -t, atol=1e-9)
    assert np.allclose(right / np.linalg.norm(right), -t, atol=1e-6)
    assert np.isclose(np.linalg.norm(left), 4 * prm[ProfileParam.WALL_LENGTH])
    assert np.isclose(np.linalg.norm(right), 4 * prm[ProfileParam.FLAP_LENGTH], rtol=1e-5)
    ends = profile_points(prm, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(ends[0], prm[[ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]])
    assert np.allclose(ends[1], prm[[ProfileParam.B0_X, ProfileParam.B0_Y]])
    assert np.allclose(ends[2], prm[[ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]])


def test_shell_offset_is_thickness_along_the_surface_normal():
    design = oval_design(seed=4)
    surface = SweptSurface.for_design(design, RES, "cpu")
    nodes, normals, _ = surface.evaluate_design(design, sweeps=0)
    n = RES.n_u * RES.n_t
    offset = nodes[:n] - nodes[n:]
    assert np.allclose(np.linalg.norm(offset, axis=1), design.thickness, atol=1e-12)
    assert np.allclose(offset / design.thickness, normals[:n], atol=1e-12)
    # At the contact ridge the surface normal points to the face (-n).
    ridge = normals[:n].reshape(RES.n_t, RES.n_u, 3)[:, RES.n_u // 2]
    assert (ridge @ design.normal < -0.9).all()


def _loss_weights(count, seed=0):
    return np.random.default_rng(seed).normal(size=(count, 3))


@pytest.mark.parametrize("sweeps", [0, 2])
def test_tape_gradient_matches_central_differences(sweeps):
    design = oval_design(seed=5, control_count=8, key_count=5)
    res = ShellResolution(n_u=5, n_t=12, n_h=2)
    surface = SweptSurface.for_design(design, res, "cpu")
    w = _loss_weights(res.node_count)
    cp, kp = surface.design_arrays([design], requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = surface.evaluate(cp, kp, np.array([sweeps]), requires_grad=True)
    tape.backward(grads={out.nodes: wp.array(w[None], dtype=wp.vec3d, device="cpu")})
    grad_cp = cp.grad.numpy()[0]
    grad_kp = kp.grad.numpy()[0]

    def loss(d):
        return float(np.sum(w * shell_nodes(d, res.n_u, res.n_t, res.n_h, sweeps)))

    h = 1e-5
    for attr, grad in (("control_points", grad_cp), ("key_profiles", grad_kp)):
        base = getattr(design, attr)
        fd = np.zeros_like(base)
        for idx in np.ndindex(base.shape):
            plus, minus = design.copy(), design.copy()
            getattr(plus, attr)[idx] += h
            getattr(minus, attr)[idx] -= h
            fd[idx] = (loss(plus) - loss(minus)) / (2 * h)
        err = np.abs(grad - fd).max() / np.abs(fd).max()
        assert err < 1e-7, f"{attr}: relative gradient error {err:.2e}"
        assert np.abs(fd).max() > 1e-3  # the parameters do move the nodes


def test_batch_equals_single_designs():
    designs = [oval_design(seed=s) for s in (6, 7, 8)]
    surface = SweptSurface.for_design(designs[0], RES, "cpu")
    cp, kp = surface.design_arrays(designs)
    batch = surface.evaluate(cp, kp, np.array([0, 3, 1])).nodes.numpy()
    for d, (design, sweeps) in enumerate(zip(designs, (0, 3, 1))):
        single, _, _ = surface.evaluate_design(design, sweeps=sweeps)
        assert np.array_equal(batch[d], single)


def test_relaxation_resolves_crossing_frames_at_high_curvature():
    # A pinched oval: the wall and flap footprints of neighbouring profiles cross at the
    # pinched top and bottom until the frames are relaxed.
    design = oval_design(rx=40.0, ry=50.0, squeeze=0.5)
    design.key_profiles[:, ProfileParam.FLAP_END_X] = -18.0
    res = ShellResolution(n_u=11, n_t=50, n_h=2)
    surface = SweptSurface.for_design(design, res, "cpu")
    cp, kp = surface.design_arrays([design])
    raw = surface.evaluate(cp, kp, np.array([0]))
    assert footprint_crossings(raw.nodes.numpy()[0], raw.tangents.numpy()[0], res, design.normal) > 0
    sweeps = surface.relaxation_sweeps(design)
    assert sweeps > 0
    relaxed = surface.evaluate(cp, kp, np.array([sweeps]))
    assert footprint_crossings(relaxed.nodes.numpy()[0], relaxed.tangents.numpy()[0], res, design.normal) == 0


def test_relaxation_reports_a_trajectory_too_curved_to_fix():
    design = oval_design(rx=40.0, ry=50.0, squeeze=0.7)
    design.key_profiles[:, ProfileParam.FLAP_END_X] = -18.0
    surface = SweptSurface.for_design(design, ShellResolution(n_u=11, n_t=50, n_h=2), "cpu")
    with pytest.raises(ValueError, match="too curved"):
        surface.relaxation_sweeps(design)
