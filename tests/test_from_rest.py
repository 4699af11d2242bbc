"""Designs checked from rest (DesignMap.check_from_rest, ``[design] from_rest``): every accepted
step stands at the equilibrium its cushion reaches from rest, so a design is never reported better
than a patient putting it on would find it.  On ict_id04 (shared faces) the full-face template on
a coarse shell has more than one equilibrium along the design (the warm-started solve and the one
from rest differ); on the coarse headform they never do."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from design_scenes import coarse_setup

from warpmask.commands.design import design_solver_settings, run_design
from warpmask.commands.fit import fit
from warpmask.commands.placement import setup_scene
from warpmask.design.map import FROM_REST_TOLERANCE, DesignMap
from warpmask.design.settings import DesignSettings, design_settings
from warpmask.io.scene import scene_from_mapping

COARSE = {"n_u": 7, "n_t": 30, "n_h": 2}
# ict_id04's warm-started and from-rest equilibria differ where the from-rest solve starts at the
# full contact weights (the contact-weight ladder of a solve from rest lands elsewhere).
DIRECT = {"ladder": False}


def _from_rest(setup, design, scene):
    """E_leak, E_comf of ``design`` fitted from rest on the scene's face, in a model of its own."""
    result = fit(setup_scene(scene, design=design), design_solver_settings(scene.solver, DesignSettings()))
    return result.measures


def test_every_step_of_a_design_on_a_face_with_several_equilibria_stands_from_rest(faces_dir):
    scene = scene_from_mapping(
        {
            "face": {"path": str(faces_dir / "ict_id04_neutral.ply")},
            "cushion": {"template": "full-face"},
            "discretisation": COARSE,
        }
    )
    setup = setup_scene(scene)
    settings = design_settings(scene.design, steps=4)
    solver = replace(scene.solver, **DIRECT)
    result = run_design(setup, settings, solver)
    assert result.from_rest["checked"] and result.from_rest["switches"] > 0  # the case this test is about
    switched = [r for r in result.optimiser.history if r.evaluation.tracked_objective is not None]
    assert switched, "an accepted step stands from rest where its warm start landed elsewhere"
    for r in switched:
        gap = abs(r.objective - r.evaluation.tracked_objective) / r.objective
        assert gap > FROM_REST_TOLERANCE
    # The reported final cushion, fitted from rest in a model of its own, has the reported measures.
    final = result.final.terms[0]
    measures = _from_rest(setup, result.design, replace(scene, solver=solver))
    assert measures.e_leak == pytest.approx(final["E_leak"], rel=1e-4)
    assert measures.e_comf == pytest.approx(final["E_comf"], rel=1e-4)


def test_on_a_single_equilibrium_the_check_changes_nothing():
    setup = coarse_setup()
    settings = DesignSettings()
    design_map = DesignMap(setup.model, solver_settings=design_solver_settings(setup.scene.solver, settings))
    z = 0.2 * np.random.default_rng(0).normal(size=design_map.variable_count)
    warm = design_map.evaluate(z, True)
    checked, moved = design_map.check_from_rest(warm)
    assert checked is warm and not moved.any()
    assert (design_map.from_rest_checks, design_map.from_rest_switches) == (1, 0)
    # The check's from-rest solve lands where the warm start did: the same objective to the solve's tolerance.
    rest = design_map.evaluate(z, from_rest=True)
    assert rest.objective == pytest.approx(warm.objective, rel=1e-6)
    off = run_design(setup, design_settings(DesignSettings(from_rest=False), steps=3), setup.scene.solver)
    on = run_design(setup, design_settings(DesignSettings(), steps=3), setup.scene.solver)
    assert off.from_rest["checks"] == 0 and on.from_rest["checks"] >= 3 and on.from_rest["switches"] == 0
    assert on.final.objective == pytest.approx(off.final.objective, rel=1e-8)


def test_a_batch_checks_each_face_from_rest_and_takes_the_steps_it_takes_alone(faces_dir):
    """ict_id04 (its steps switch to the from-rest equilibrium) beside the headform (none do) in
    one batch: each face's accepted steps and values are those of its design alone."""
    from warpmask.commands.design import run_design_batch
    from warpmask.sim.model import ModelBuilder

    tables = {"cushion": {"template": "full-face"}, "discretisation": COARSE}
    scenes = [
        scene_from_mapping({"face": {"path": str(faces_dir / "ict_id04_neutral.ply")}, **tables}),
        scene_from_mapping({"face": {"headform": "medium"}, **tables}),
    ]
    setups = [setup_scene(s) for s in scenes]
    builder = ModelBuilder()
    for s in setups:
        builder.add_cushion(s.design, builder.add_face(s.face))
    model = builder.finalize(resolution=setups[0].scene.resolution, material=setups[0].scene.material, device="cpu")
    settings = design_settings(DesignSettings(), steps=3)
    solver = replace(scenes[0].solver, **DIRECT)
    batch = run_design_batch(model, setups, settings, solver)
    assert batch[0].from_rest["switches"] > 0 and batch[1].from_rest["switches"] == 0
    for setup, result in zip(setups, batch):
        alone = run_design(setup, settings, solver)
        assert [r.objective for r in result.optimiser.history] == pytest.approx(
            [r.objective for r in alone.optimiser.history], rel=1e-6
        )
        assert [r.evaluation.tracked_objective is None for r in result.optimiser.history] == [
            r.evaluation.tracked_objective is None for r in alone.optimiser.history
        ]
