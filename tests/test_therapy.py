"""Therapy pressure, strap force and the seal check (issue: beyond the paper, 10).

The pressure load against p x area on a block and on the cushion's air side, its potential
against its forces, the frame's force balance at the solved strap position (against an
independent sum of the contact and pressure forces), the seal check on built pressure fields,
the bisections, the design gradient under pressure against central differences, and the scene
table and CLI.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import warp as wp
from design_scenes import coarse_setup, scene_file
from meshes import box_mesh, plane_face
from test_design_gradients import TIGHT, _directional_errors

from warpmask.design.map import DesignMap
from warpmask.geometry.tetmesh import boundary_faces
from warpmask.io.scene import SceneError, scene_from_mapping
from warpmask.sim.model import tet_mesh_model
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings, SolveStatus
from warpmask.therapy.fit import connector_areas, mask_axes, solve_therapy
from warpmask.therapy.seal import _bisect, _sealed, seal_report
from warpmask.therapy.settings import CMH2O_MPA, PressureLoad, TherapySettings

P20 = 20.0 * CMH2O_MPA  # [MPa]


@pytest.fixture(scope="module")
def setup():
    return coarse_setup()


def test_pressure_on_a_block_face_is_p_times_area_and_the_fixed_base_carries_it():
    """A 10 x 10 x 5 mm block, base fixed, p on its top: the load sums to -p A e_z, and at the
    equilibrium the fixed base nodes carry p A."""
    nodes, tets = box_mesh(size=(10.0, 10.0, 5.0), cells=(4, 4, 2))
    fixed = nodes[:, 2] < 1e-9
    model = tet_mesh_model(nodes, tets, fixed, plane_face(-50.0), device="cpu")
    faces = boundary_faces(tets)
    top = faces[(nodes[faces][:, :, 2] > 5.0 - 1e-9).all(axis=1)]
    p = 0.01  # [MPa]
    solver = SolverQuasiStatic(model, SolverSettings(tolerance=1e-10))
    solver.set_pressure(p, triangles=top)
    load = solver.load.numpy()[0]
    assert np.allclose(load.sum(axis=0), [0.0, 0.0, -p * 100.0], atol=1e-12)
    assert np.all(load[~(nodes[:, 2] > 5.0 - 1e-9)] == 0.0)  # only the top nodes are loaded
    state, report = solver.solve(model.state())
    f, _ = solver.elastic_forces(state.positions)
    base = f.numpy()[0][fixed].sum(axis=0)
    assert np.allclose(base, [0.0, 0.0, -p * 100.0], atol=1e-8)  # the base holds the block down against p A
    # The load is dead: its potential -f . u is the energy the solver minimises.
    u = state.positions.numpy()[0] - nodes
    assert u[:, 2].min() < 0.0  # pressed down
    assert report.residual_norm[0] < 1e-8


def test_pressure_load_is_the_gradient_of_its_potential(setup):
    """-dE/dx = f with the load's potential in E (central differences of the energy)."""
    solver = SolverQuasiStatic(setup.model, SolverSettings())
    solver.set_pressure(P20)
    rng = np.random.default_rng(0)
    rest = setup.model.rest.numpy()
    x0 = rest + 0.1 * rng.normal(size=rest.shape)
    v = rng.normal(size=x0.shape)
    h = 1e-5

    def energy(x):
        return solver.elastic_forces(wp.array(x, dtype=wp.vec3d))[1].numpy()[0]

    f, _ = solver.elastic_forces(wp.array(x0, dtype=wp.vec3d))
    fd = (energy(x0 + h * v) - energy(x0 - h * v)) / (2 * h)
    assert np.isclose(-np.sum(f.numpy() * v), fd, rtol=1e-7)


def test_air_side_pressure_is_p_times_its_vector_area_and_a_closed_shell_nets_zero(setup):
    model = setup.model
    topo = model.topology
    x = model.rest.numpy()[0]
    solver = SolverQuasiStatic(model, SolverSettings())
    solver.set_pressure(P20)
    tri = x[topo.air_faces]
    vector_area = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(axis=0)
    assert np.allclose(solver.load.numpy()[0].sum(axis=0), -P20 * vector_area, rtol=1e-12, atol=1e-12)
    # The air presses the flap onto the face (-n), less than it pushes the frame off (+n).
    push = -P20 * vector_area @ setup.design.normal
    opening = P20 * connector_areas(model, model.rest.numpy(), mask_axes(model))[0]
    assert push < 0.0 and opening + push > 0.0
    solver.set_pressure(P20, triangles=topo.boundary_faces)
    load = solver.load.numpy()[0]
    scale = P20 * np.abs(tri).max() ** 2
    assert np.abs(load.sum(axis=0)).max() < 1e-12 * scale
    assert np.abs(np.cross(x, load).sum(axis=0)).max() < 1e-12 * scale * np.abs(x).max()


def test_no_pressure_and_no_strap_is_the_plain_fit(setup):
    solver = SolverQuasiStatic(setup.model, SolverSettings())
    plain, _ = solver.solve(setup.model.state())
    fit = solve_therapy(SolverQuasiStatic(setup.model, SolverSettings()), setup.model.state(), TherapySettings())
    assert fit.solves == 1 and fit.offset[0] == 0.0
    assert np.array_equal(fit.state.positions.numpy(), plain.positions.numpy())


@pytest.mark.parametrize("load", [PressureLoad.REST, PressureLoad.FOLLOWER])
def test_strap_force_balances_the_frame_at_the_solved_position(setup, load):
    """At the solved offset the strap force equals R + p A_conn within the tolerance, and R (read
    at the connector nodes) equals the contact plus the pressure forces along the axis, summed
    over the cushion (an independent sum: the internal forces cancel)."""
    model = setup.model
    solver = SolverQuasiStatic(model, SolverSettings(tolerance=1e-9))
    settings = TherapySettings(pressure=20.0, strap_force=20.0, load=load)
    fit = solve_therapy(solver, model.state(), settings)
    assert fit.balanced[0], fit.reason
    assert fit.report.status[0].value == "converged"
    assert abs(fit.strap_force[0] - 20.0) <= settings.strap_tolerance * 20.0
    assert fit.offset[0] != 0.0  # the frame moved from the displacement-controlled placement
    axis = mask_axes(model)[0]
    solver.set_rest(fit.rest)
    g, _, _, phi, _ = solver.gradient(fit.state.positions)
    free = ~solver.fixed_mask
    contact = -(g.numpy()[0] + fit.forces.numpy()[0])  # -grad C at the free nodes: g = grad C - f
    total = contact[free].sum(axis=0) @ axis + solver.load.numpy()[0].sum(axis=0) @ axis
    assert total == pytest.approx(fit.reaction[0], rel=1e-6)
    assert fit.connector_area[0] > 1000.0  # a full-face opening [mm^2]
    # Pressing with more strap force moves the frame further toward the face.
    harder = solve_therapy(
        SolverQuasiStatic(model, SolverSettings(tolerance=1e-9)),
        model.state(),
        TherapySettings(pressure=20.0, strap_force=35.0, load=load),
    )
    assert harder.offset[0] > fit.offset[0]


def test_a_reaction_that_jumps_across_the_strap_force_balances_the_frame_at_the_jump(setup, monkeypatch):
    """A contact switching on as the frame moves makes the reaction jump (on a shared face, 0.12 N
    within 1e-6 mm of frame travel at a 15 N strap): no frame position balances the strap force
    to its tolerance, and the frame sits at the jump.  A reaction made a step at a known offset
    (10 N shallower, 30 N deeper than 1.3 mm, against a 20 N strap) is balanced there, to the
    offset tolerance, with the jump's residual reported; without the jump rule it would not be."""
    import warpmask.therapy.fit as therapy_fit

    model = setup.model
    axis = mask_axes(model)[0]
    placed = model.rest_numpy(0)
    solver = SolverQuasiStatic(model, SolverSettings())

    def stepped(solver_, forces, axes):
        offset = float(((placed - solver_.rest.numpy()[0]) @ axis).mean())  # toward the face [mm]
        return np.array([30.0 if offset > 1.3 else 10.0])

    monkeypatch.setattr(therapy_fit, "frame_reactions", stepped)
    settings = TherapySettings(strap_force=20.0)
    fit = solve_therapy(solver, model.state(), settings)
    assert fit.balanced[0], fit.reason
    assert fit.offset[0] == pytest.approx(1.3, abs=2 * settings.offset_tolerance)
    assert fit.balance_residual[0] == pytest.approx(10.0)
    strict = solve_therapy(solver, model.state(), replace(settings, offset_tolerance=0.0))
    assert not strict.balanced[0] and "not balanced after" in strict.reason[0]


def test_a_strap_too_weak_for_the_air_is_reported_not_raised(setup):
    model = setup.model
    settings = TherapySettings(pressure=20.0, strap_force=1.0)  # p A_conn alone is about 12 N
    fit = solve_therapy(SolverQuasiStatic(model, SolverSettings()), model.state(), settings)
    assert not fit.balanced[0]
    assert "lift the mask" in fit.reason[0] and "strap force" in fit.reason[0]


def test_a_mask_the_air_lifts_off_the_face_does_not_seal_and_fails_no_search(setup):
    """A seal search tries strap forces too weak for the air: the mask then sits off the face, an
    equilibrium without contact, which does not seal; it must not end the search as a failure."""
    model = setup.model
    solver = SolverQuasiStatic(model, SolverSettings())
    settings = TherapySettings(pressure=20.0, max_offset=14.0)  # the frame may draw back clear of the skin
    p = settings.pressure * CMH2O_MPA
    fit = solve_therapy(solver, model.state(), settings, pressure=p, strap_force=1.0)
    assert fit.report.status[0] is SolveStatus.NO_CONTACT  # the path under test: lifted off the face
    sealed, failed = _sealed(solver, model.state(), settings, pressure=p, strap_force=np.array([1.0]))
    assert not sealed[0] and failed == [""]


def _band_field(n_t=12, n_u=8, lo=2, hi=5, value=0.01):
    grid = np.arange(n_t * n_u).reshape(n_t, n_u)
    pressure = np.zeros(n_t * n_u)
    for j in range(n_t):
        pressure[grid[j, lo:hi]] = value
    positions = np.stack([grid.ravel() % n_u, grid.ravel() // n_u, np.zeros(n_t * n_u)], axis=1).astype(float)
    return grid, pressure, positions


def test_seal_check_of_a_sealing_band():
    grid, pressure, x = _band_field()
    report = seal_report(grid, pressure, x, P20)
    assert report.sealed and report.ring_closed
    assert np.allclose(report.margin, 0.01 - P20)
    assert np.all(report.band == [2, 4]) and np.allclose(report.band_width, 2.0)


def test_seal_check_finds_a_gap_and_its_place():
    grid, pressure, x = _band_field()
    pressure[grid[7]] = 0.5 * P20  # profile 7 touches, but below the air pressure
    report = seal_report(grid, pressure, x, P20)
    assert not report.sealed
    assert report.weakest == 7 and report.margin[7] == pytest.approx(-0.5 * P20)
    assert np.all(report.band[7] == -1)
    assert np.allclose(report.weakest_point, x[grid[7, 1]])  # the peak of a flat row: its first node past the connector
    mapping = report.to_mapping()
    assert mapping["unsealed_profiles"] == 1 and mapping["min_margin_cmH2O"] == pytest.approx(-10.0)


def test_seal_check_joins_the_ring_through_any_sealed_run_of_a_profile():
    """Every profile seals at u = 2..4; profile 7 presses harder at u = 6..7, apart from that:
    its peak's band does not touch its neighbours', but the ring closes through its other run.
    Runs of one profile that do not touch are not joined (the seal line cannot cross the gap)."""
    grid, pressure, x = _band_field(value=0.005)
    pressure[grid[7, 6:8]] = 0.01
    report = seal_report(grid, pressure, x, P20)
    assert np.all(report.band[7] == [6, 7])  # the band reported is the peak's
    assert report.ring_closed and report.sealed
    pressure[grid[7, 2:5]] = 0.0  # now profile 7 seals only apart from its neighbours
    assert not seal_report(grid, pressure, x, P20).ring_closed


def test_seal_check_needs_the_bands_to_join_around_the_mask():
    """Every profile seals, but the bands jump across the profile between two neighbours: air
    leaks between them."""
    grid, pressure, x = _band_field()
    pressure[grid[6:]] = 0.0
    for j in range(6, 12):
        pressure[grid[j, 6:8]] = 0.01  # u = 6..7: no overlap with 2..4 of profiles 0..5
    report = seal_report(grid, pressure, x, P20)
    assert np.all(report.margin > 0.0) and not report.ring_closed and not report.sealed


def test_bisections_find_the_threshold_and_say_when_it_is_out_of_range(setup):
    solver = SolverQuasiStatic(setup.model, SolverSettings())
    for threshold, increasing, expected in (
        (13.7, False, "found"),
        (45.0, False, "above-range"),
        (-1.0, False, "below-range"),
        (22.0, True, "found"),
        (70.0, True, "below-range"),
    ):

        def sealed_at(values, _state, t=threshold, inc=increasing):
            return ((values >= t) if inc else (values <= t)), [""]

        hi = 40.0 if not increasing else 60.0
        search = _bisect(sealed_at, None, 0.0, hi, 10, increasing=increasing, solver=solver)
        assert search.status[0] == expected
        assert np.isnan(search.changes_back_at[0])
        if expected == "found":
            assert abs(search.value[0] - threshold) <= hi / 2**10
            assert (search.value[0] <= threshold) != increasing or search.value[0] == threshold


def test_a_seal_that_opens_again_under_a_harder_strap_is_found_at_its_least_force(setup):
    """Sealed only between 17 and 50 N (a strap force that folds the flap open again): a
    bisection between the range's ends would call it never sealed; the scan finds the least force
    and says where the seal is lost again.  A pressure search whose seal comes back higher up is
    reported the same way."""
    solver = SolverQuasiStatic(setup.model, SolverSettings())

    def sealed_at(values, _state):
        return (values >= 17.0) & (values <= 50.0), [""]

    search = _bisect(sealed_at, None, 0.0, 60.0, 10, increasing=True, solver=solver)
    assert search.status[0] == "found"
    assert abs(search.value[0] - 17.0) <= 60.0 / 2**10 and search.value[0] >= 17.0
    assert search.changes_back_at[0] == pytest.approx(60.0)  # the first scanned force past 50 N
    assert search.to_mapping(unit="N")["changes_back_at_N"] == pytest.approx(60.0)

    def held_at(values, _state):
        return (values <= 12.0) | (values >= 35.0), [""]

    search = _bisect(held_at, None, 0.0, 40.0, 10, increasing=False, solver=solver)
    assert search.status[0] == "found" and abs(search.value[0] - 12.0) <= 40.0 / 2**10
    assert search.changes_back_at[0] == pytest.approx(40.0)


def test_design_gradient_under_pressure_matches_central_differences(setup):
    """The pressure on the rest air side is part of the adjoint gradient (through set_rest on
    the tape): the gradient with the load matches differences, and differs from the one without."""
    design_map = DesignMap(setup.model, solver_settings=TIGHT, pressure=P20)
    rng = np.random.default_rng(0)
    z = 0.3 * rng.normal(size=design_map.variable_count)
    directions = rng.normal(size=(3, z.size))
    base, errors = _directional_errors(design_map, z, directions)
    assert errors.max() < 1e-3, errors
    dry = DesignMap(setup.model, solver_settings=TIGHT).evaluate(z, True)
    assert not np.allclose(dry.gradient, base.gradient, rtol=1e-3)


def test_therapy_table_is_validated(tmp_path):
    base = {"face": {"headform": "medium"}}
    scene = scene_from_mapping({**base, "therapy": {"pressure": 12.0, "strap_force": 20.0, "load": "rest"}})
    assert (
        scene.therapy.pressure == 12.0 and scene.therapy.strap_force == 20.0 and scene.therapy.load is PressureLoad.REST
    )
    assert scene_from_mapping(base).therapy is None
    for bad, words in (
        ({"pressure": -1.0}, "cmH2O"),
        ({"pressure": 2000.0}, "cmH2O"),
        ({"load": "wind"}, "follower or rest"),
        ({"strap_force": 0.0}, "positive"),
        ({"psi": 3}, "unknown key"),
    ):
        with pytest.raises(SceneError, match=words):
            scene_from_mapping({**base, "therapy": bad})


def test_fit_cli_reports_the_seal_and_the_searches(tmp_path, capsys):
    from warpmask.cli import main

    scene = scene_file(tmp_path, therapy={"pressure": 12.0, "strap_force": 30.0})
    out = tmp_path / "fit"
    assert main(["fit", str(scene), "--out", str(out), "--device", "cpu"]) == 0
    t = json.loads((out / "fit.json").read_text())["therapy"]
    assert t["settings"]["control"] == "force" and t["fit"]["balanced"]
    assert t["fit"]["strap_force_N"] == pytest.approx(30.0, rel=2e-3)
    assert len(t["seal"]["margin_along_trajectory_MPa"]) == 16
    # The coarse cushion on the rigid headform leaks at 12 cmH2O (a profile that only grazes the
    # skin has no contact pressure): the highest pressure it seals with 30 N is then below 12,
    # bracketed by the search, and no strap force in the searched range seals 20 cmH2O.
    assert not t["seal"]["sealed"] and t["seal"]["unsealed_profiles"] > 0
    highest = t["highest_sealed_pressure"]
    assert highest["status"] == "found" and 0.0 <= highest["value_cmH2O"] < 12.0
    low, high = highest["bracket_cmH2O"]
    assert low <= highest["value_cmH2O"] <= high and high - low < 1.0
    least = t["least_sealing_strap_force"]
    assert least["pressure_cmH2O"] == 20.0 and least["status"] == "below-range" and least["value_N"] == float("inf")
    assert "therapy: at 12 cmH2O" in capsys.readouterr().out
    # --pressure overrides the scene's.
    assert main(["fit", str(scene), "--out", str(tmp_path / "fit2"), "--pressure", "4", "--device", "cpu"]) == 0
    assert json.loads((tmp_path / "fit2" / "fit.json").read_text())["therapy"]["fit"][
        "pressure_cmH2O"
    ] == pytest.approx(4.0)


def test_seal_objective_gradient_matches_central_differences(setup):
    """The strap force and the seal deficit at 20 cmH2O (the distances to the skin on the tape
    too) against central differences of the whole objective."""
    from warpmask.design.weights import ObjectiveWeights

    weights = ObjectiveWeights(leak=0.0, comfort=0.0, strap=1.0, seal=10.0)
    design_map = DesignMap(setup.model, solver_settings=TIGHT, weights=weights, pressure=P20)
    rng = np.random.default_rng(0)
    z = 0.3 * rng.normal(size=design_map.variable_count)
    base, errors = _directional_errors(design_map, z, rng.normal(size=(3, z.size)))
    assert errors.max() < 1e-4, errors
    assert base.terms[0]["seal_deficit"] > 0.0 and base.terms[0]["strap_N"] > 0.0


def test_seal_deficit_counts_the_profiles_below_the_target_and_the_bands_that_do_not_join():
    """On built fields: every profile pressing at twice the target at one node adds nothing; a
    profile without contact 0.5 mm from the skin adds about 1 + margin + 0.5 for each of its two
    neighbour pairs (over n_t); bands that are all sealed but jump across the profile between two
    neighbours add for each pair where they jump."""
    from warpmask.design.seal_objective import GAP_SCALE, MARGIN, SealObjective

    setup = coarse_setup()
    model = setup.model
    grid = model.topology.surface_grid
    n_t = grid.shape[0]
    seal = SealObjective(model, pressure=P20, strap_weight=0.0, seal_weight=1.0)

    def deficit(columns, gap_profile=None):
        area = np.full((1, model.node_count), 2.0)
        force = np.zeros((1, model.node_count, 3))
        phi = np.full((1, model.node_count), 5.0)  # far from the skin but for the pressing nodes
        for j, i in enumerate(columns):
            force[0, grid[j, i], 2] = 2.0 * P20 * 2.0  # twice the target pressure
            phi[0, grid[j, i]] = 0.0
        if gap_profile is not None:
            j, gap = gap_profile
            force[0, grid[j, columns[j]]] = 0.0
            phi[0, grid[j, columns[j]]] = gap
        objective = wp.zeros(1, dtype=wp.float64)
        _, value = seal.launch(
            *(wp.array(a, dtype=t) for a, t in ((force, wp.vec3d), (area, wp.float64), (phi, wp.float64))),
            objective,
            requires_grad=False,
        )
        assert objective.numpy()[0] == pytest.approx(value.numpy()[0])
        return value.numpy()[0]

    assert deficit([2] * n_t) < 1e-6
    gap = 0.5
    assert deficit([2] * n_t, gap_profile=(4, gap)) == pytest.approx(
        2.0 * (1.0 + MARGIN + gap / GAP_SCALE) / n_t, rel=3e-2
    )
    jumped = deficit([1] * (n_t // 2) + [4] * (n_t - n_t // 2))  # the bands jump at two pairs
    assert jumped > 2.0 * (1.0 + MARGIN) / n_t


def test_seal_objective_settings_from_the_scene():
    from warpmask.design.settings import design_settings_from_table

    s = design_settings_from_table({"objective": "seal"})
    assert (s.weights.leak, s.weights.comfort, s.weights.strap, s.weights.seal) == (0.0, 0.0, 1.0, 10.0)
    assert design_settings_from_table({}).weights.strap == 0.0
    from warpmask.io.scene import load_scene

    shipped = load_scene("seal_soft_tissue")
    assert shipped.design.weights.seal == 10.0
    assert shipped.tissue.stiffness == pytest.approx(0.01) and shipped.therapy.seal_target == 20.0
    with pytest.raises(SceneError, match="objective"):
        scene_from_mapping({"face": {"headform": "medium"}, "design": {"objective": "comfort"}})


def test_seal_check_on_a_cushion_built_to_seal_and_one_built_to_leak():
    """FEM cases: the coarse cushion on a soft-tissue layer seals 4 cmH2O all around; the same
    cushion with one key profile's ridge lifted 4 mm off the skin leaks, and the weakest place is
    at that key profile."""
    from warpmask.geometry.cushion import ProfileParam
    from warpmask.sim.model import ModelBuilder
    from warpmask.therapy.seal import seal_reports
    from warpmask.therapy.tissue import TissueSettings, apply_tissue

    setup = coarse_setup()
    lifted = setup.design.copy(name="lifted")
    key = 3
    lifted.key_profiles[key, ProfileParam.B0_Y] += 4.0  # the ridge moves 4 mm toward the connector, off the skin
    builder = ModelBuilder()
    face = builder.add_face(setup.face)
    for d in (setup.design, lifted):
        builder.add_cushion(d, face)
    model = builder.finalize(resolution=setup.model.resolution, device="cpu")
    solver = SolverQuasiStatic(model, SolverSettings(tolerance=1e-9))
    apply_tissue(solver, TissueSettings(young=0.05, thickness=5.0))
    fit = solve_therapy(solver, model.state(), TherapySettings(pressure=4.0))
    sealing, leaking = seal_reports(model, fit)
    assert sealing.sealed and sealing.min_margin > 0.0
    assert not leaking.sealed and leaking.min_margin < 0.0
    t_key = lifted.key_t[key]
    distance = min(abs(leaking.weakest_t - t_key), 1.0 - abs(leaking.weakest_t - t_key))
    assert distance <= 1.5 / model.resolution.n_t, (leaking.weakest_t, t_key)
    # The leak estimate: nothing where the cushion touches all around; through the lifted ridge's
    # gap far past the 24 L/min limit, and only near it (warpmask.therapy.seal.profile_leaks).
    from warpmask.therapy.settings import SealCriterion

    assert sealing.leak_flow == 0.0
    assert leaking.leak_flow > TherapySettings().leak_limit
    n_t = model.resolution.n_t
    t = np.arange(n_t) / n_t
    far = np.minimum(np.abs(t - t_key), 1.0 - np.abs(t - t_key)) > 2.5 / n_t
    assert np.all(leaking.leak[far] == 0.0) and leaking.leak[~far].max() > 0.0
    by_leak = replace(leaking, criterion=SealCriterion.LEAK)
    assert not by_leak.sealed and replace(sealing, criterion=SealCriterion.LEAK).sealed
    assert by_leak.to_mapping()["leak_flow_L_per_min"] == pytest.approx(leaking.leak_flow)


def test_the_frame_moves_no_further_than_the_scene_s_max_offset():
    """``[therapy] max_offset`` bounds the force-controlled frame: a 20 N strap balances the coarse
    cushion more than 1 mm from its placement, so with max_offset = 1 mm the fit stops there and says so."""
    setup = coarse_setup()
    solver = SolverQuasiStatic(setup.model, TIGHT)
    free = solve_therapy(solver, setup.model.state(), TherapySettings(strap_force=20.0))
    assert free.balanced[0] and abs(free.offset[0]) > 1.0
    held = solve_therapy(solver, setup.model.state(), TherapySettings(strap_force=20.0, max_offset=1.0))
    assert not held.balanced[0] and abs(held.offset[0]) == pytest.approx(1.0)
    assert "1.0 mm from the scene's" in held.reason[0]
    scene = scene_from_mapping({"face": {"headform": "medium"}, "therapy": {"max_offset": 9.0}})
    assert scene.therapy.max_offset == 9.0
    with pytest.raises(SceneError, match=r"\[therapy\] max_offset = 12 mm must be at most 10 mm"):
        scene_from_mapping({"face": {"headform": "medium"}, "therapy": {"max_offset": 12.0}})
