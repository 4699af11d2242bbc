"""The shipped clinical scene: the frame held by a strap, soft tissue, the seal objective with a
comfort term at the held strap force.  On a coarse cushion of its headform: the design starts
where the strap balances the initial cushion and keeps that force while it lowers its objective.
(Whether its cushion seals with less strap force than the baselines is a benchmark,
docs/clinical.md, not a test.)"""

from __future__ import annotations

import pytest

from warpmask.commands.design import run_design
from warpmask.commands.fit import solver_settings
from warpmask.commands.placement import setup_scene
from warpmask.design.rigid_placement import PlacementSettings
from warpmask.design.settings import DesignObjective, design_settings
from warpmask.geometry.templates import CushionSize
from warpmask.io.scene import load_scene, load_scene_tables, scene_from_mapping
from warpmask.therapy.settings import CMH2O_MPA, FrameControl


def test_the_clinical_scene_is_force_controlled_on_soft_tissue_and_designs_for_the_seal_with_comfort():
    scene = load_scene("clinical")
    assert scene.therapy.control is FrameControl.FORCE and scene.therapy.strap_force == 20.0
    assert scene.therapy.seal_target == 20.0 and scene.therapy.pressure == 20.0
    assert scene.tissue is not None and scene.tissue.young == pytest.approx(0.05)
    w = scene.design.weights
    assert DesignObjective(load_scene_tables("clinical")["design"]["objective"]) is DesignObjective.SEAL
    assert w.seal > 0.0 and w.comfort > 0.0 and w.hold_force > 0.0 and w.strap == 0.0


def test_a_clinical_design_keeps_the_strap_force_it_starts_at():
    tables = load_scene_tables("clinical")
    tables["discretisation"] = {"n_u": 5, "n_t": 16, "n_h": 2}
    scene = scene_from_mapping(tables)
    result = run_design(
        setup_scene(scene, device="cpu"), design_settings(scene.design, steps=4), solver_settings(scene.solver)
    )
    first, last = result.initial.terms[0], result.final.terms[0]
    assert result.final.objective < result.initial.objective
    # The frame sits where the 20 N strap balances the initial cushion under the 20 cmH2O it
    # designs for: the cushion's push is the strap's 20 N less the air's on the connector.
    assert 0.0 < first["frame_force_N"] < 20.0
    assert last["frame_force_N"] == pytest.approx(first["frame_force_N"], rel=0.05)  # held, not pressed less


def test_under_a_strap_every_size_is_placed_where_the_strap_balances_it():
    """The placement search of a force-controlled scene scores each size at the patient's strap
    force: each is balanced by the strap before it is scored (a larger cushion's connector takes
    more of the strap for the air, so one frame force for all would favour it), with no held
    force; the chosen one's rigid placement then holds its own force."""
    from warpmask.commands.choose_placement import choose_placement
    from warpmask.commands.design import _strap_placed, design_map_for

    tables = load_scene_tables("clinical")
    tables["discretisation"] = {"n_u": 5, "n_t": 16, "n_h": 2}
    scene = scene_from_mapping(tables)
    solver = solver_settings(scene.solver)
    balanced, held = [], []

    def at_strap(setup):
        balanced.append(setup.scene.alignment.size)
        return _strap_placed(setup, scene.therapy, solver)[0]

    target = scene.therapy.seal_target * CMH2O_MPA  # the pressure the seal objective designs for

    def start(setup, settings, **kw):
        held.append(settings.weights.hold_force)
        return design_map_for(setup.model, settings, solver, pressure=target, seal_pressure=target, **kw), setup

    placement = PlacementSettings(sizes=(CushionSize.MEDIUM, CushionSize.LARGE), steps=1)
    _, choice = choose_placement(setup_scene(scene, device="cpu"), scene.design, placement, start, at_strap=at_strap)
    assert balanced == [CushionSize.MEDIUM, CushionSize.LARGE]
    assert all("start" in row for row in choice.rows), choice.rows
    # Scored at one strap force without a held force; the rigid placement then holds it.
    assert held == [0.0, 0.0, placement.hold_force_weight]
