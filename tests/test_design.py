"""Design runs: the optimiser on the design map, the CLI, reloading, multi-expression, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from design_scenes import coarse_setup, scene_file

from warpmask.cli import main
from warpmask.commands.design import run_design
from warpmask.design.map import DesignError, DesignMap
from warpmask.design.optimizer import OptimiserSettings
from warpmask.design.settings import DesignSettings
from warpmask.design.weights import ObjectiveWeights
from warpmask.face.headform import HeadformSize, make_headform
from warpmask.geometry.cushion import ProfileParam
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import SolverSettings


def _run(weights=ObjectiveWeights(), steps=8):
    return run_design(
        coarse_setup(), DesignSettings(weights=weights, optimiser=OptimiserSettings(max_steps=steps)), SolverSettings()
    )


def test_design_lowers_both_measures_and_keeps_every_constraint():
    result = _run()
    first, last = result.initial.terms[0], result.final.terms[0]
    assert last["E_leak"] < 0.5 * first["E_leak"]
    assert last["E_comf"] < first["E_comf"]
    assert result.violations == []
    m = result.final.margins[0]
    assert (
        m["convexity"] > 0
        and m["height_field_mm"] > 0
        and m["volume_ratio"] > 0
        and m["offset"] > 0
        and m["boundary_mm"] == 0.0
    )
    # The wall end (on the connector, Eq. 17) is not a design variable.
    ends = [ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]
    assert np.array_equal(result.design.key_profiles[:, ends], result.setup.design.key_profiles[:, ends])
    objectives = [r.objective for r in result.optimiser.history]
    assert all(b <= a for a, b in zip(objectives, objectives[1:]))
    for record in result.optimiser.history[1:]:
        assert record.step_size > 0 and record.seconds > 0 and record.evaluation.report.converged


def test_regularisation_keeps_the_cushion_on_the_face():
    """Lifting the ridge lowers both measures (E_leak = 0 once nothing touches): without E_regu
    the optimiser goes that way; with it the contact force and a contact band on every profile stay."""
    kept, lifted = _run(steps=12), _run(ObjectiveWeights(regularisation=0.0), steps=12)
    f0 = kept.initial.measures[0].total_force
    assert lifted.final.measures[0].total_force < 0.5 * f0
    assert kept.final.measures[0].total_force > 0.65 * f0
    assert (kept.final.measures[0].area_sum > 0).all()


def test_an_infeasible_initial_design_is_a_clear_error():
    setup = coarse_setup()
    design = setup.design.copy()
    # Bend every flap back up past its middle control point: not a height field along n.
    mid = design.key_profiles[:, ProfileParam.B0_X] - design.key_profiles[:, ProfileParam.FLAP_LENGTH] * np.cos(
        design.key_profiles[:, ProfileParam.THETA]
    )
    design.key_profiles[:, ProfileParam.FLAP_END_X] = mid + 0.5
    builder = ModelBuilder()
    builder.add_cushion(design, builder.add_face(setup.face))
    model = builder.finalize(resolution=setup.model.resolution, device="cpu")
    with pytest.raises(DesignError, match="height field"):
        DesignMap(model, solver_settings=SolverSettings())


def test_cli_design_writes_table1_history_and_a_reloadable_design(tmp_path, capsys):
    scene = scene_file(tmp_path)
    out = tmp_path / "design"
    assert main(["design", str(scene), "--out", str(out), "--steps", "3"]) == 0
    assert "design [" in capsys.readouterr().err  # the progress bar
    data = json.loads((out / "design.json").read_text())
    table = data["table1"]
    assert set(table) == {
        "face_triangles",
        "cushion_triangles",
        "tets",
        "initial_E_leak",
        "initial_E_comf",
        "optimised_E_leak",
        "optimised_E_comf",
        "initial_total_force_N",
        "optimised_total_force_N",
        "time_s",
    }
    assert table["tets"] == 320 and table["optimised_E_leak"] < table["initial_E_leak"]
    assert table["initial_total_force_N"] == pytest.approx(data["history"][0]["terms"][0]["total_force_N"])
    assert len(data["history"]) == data["steps"] + 1 == 4
    assert {"objective", "terms", "margins", "step_size", "time_s", "solve"} <= set(data["history"][1])
    assert data["valid"] and data["violations"] == []
    for name in ("cushion_surface.stl", "cushion_shell.stl", "deformed.ply"):
        assert (out / name).stat().st_size > 0
    assert trimesh.load(out / "cushion_shell.stl").is_watertight
    # Re-evaluate the optimised cushion with `fit --design`: the same measures.
    assert (
        main(
            [
                "fit",
                str(scene),
                "--design",
                str(out / "design.json"),
                "--out",
                str(tmp_path / "fit"),
                "--tolerance",
                "1e-9",
            ]
        )
        == 0
    )
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fit["measures"]["E_leak"] == pytest.approx(table["optimised_E_leak"], rel=1e-4)
    assert fit["measures"]["E_comf"] == pytest.approx(table["optimised_E_comf"], rel=1e-4)
    # Go on from it with `design --start`: it starts where the first run stopped.
    again = tmp_path / "again"
    assert (
        main(
            ["design", str(scene), "--out", str(again), "--steps", "1", "--start", str(out / "design.json"), "--quiet"]
        )
        == 0
    )
    resumed = json.loads((again / "design.json").read_text())
    assert resumed["table1"]["initial_E_leak"] == pytest.approx(table["optimised_E_leak"], rel=1e-6)


def test_cli_design_on_the_tape_path(tmp_path):
    scene = scene_file(tmp_path, design={"tape_newton_iterations": 6, "tape_cg_iterations": 80})
    out = tmp_path / "tape"
    assert main(["design", str(scene), "--out", str(out), "--steps", "2", "--gradient", "tape", "--quiet"]) == 0
    data = json.loads((out / "design.json").read_text())
    assert data["settings"]["gradient"] == "tape" and data["settings"]["solver"]["mode"] == "fixed"
    assert data["table1"]["optimised_E_leak"] < data["table1"]["initial_E_leak"]


def test_multi_expression_design_from_the_scene(tmp_path, capsys):
    # A second "expression": the same head 0.8 mm closer to the connector.
    face = make_headform(HeadformSize.MEDIUM)
    trimesh.Trimesh(face.vertices + [0.0, 0.0, 0.8], face.triangles, process=False).export(tmp_path / "closer.ply")
    expressions = {"paths": [str(tmp_path / "closer.ply")], "weights": [1.0, 3.0]}
    scene = scene_file(tmp_path, place=True, expressions=expressions)  # the placement search on, by default
    out = tmp_path / "multi"
    assert main(["design", str(scene), "--out", str(out), "--steps", "3"]) == 0
    # One cushion on several faces is designed as placed, and the console says so.
    assert "placement: off for a scene with expressions" in capsys.readouterr().err
    data = json.loads((out / "design.json").read_text())
    assert "placement" not in data
    assert data["expression_weights"] == [0.25, 0.75]
    assert len(data["optimised"]["designs"]) == 2
    initial = [d["terms"]["E_leak"] for d in data["initial"]["designs"]]
    assert initial[1] != pytest.approx(initial[0], rel=1e-3)  # two different contacts
    assert data["table1"]["initial_E_leak"] == pytest.approx(0.25 * initial[0] + 0.75 * initial[1])
    assert data["table1"]["optimised_E_leak"] < data["table1"]["initial_E_leak"]
    assert data["table1"]["optimised_E_comf"] < data["table1"]["initial_E_comf"]


def test_bad_design_file_is_a_clear_error(tmp_path, capsys):
    scene = scene_file(tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text('{"design": {"knots": [0.5]}}')
    assert main(["fit", str(scene), "--design", str(bad), "--out", str(tmp_path / "f")]) == 2
    assert "not a warpmask design" in capsys.readouterr().err
