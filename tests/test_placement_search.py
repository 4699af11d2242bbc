"""Placement and size before shape (warpmask.design.rigid_placement,
warpmask.commands.choose_placement): the rigid map and its chain rule, the placement gradient
against central differences, the sizes of a template, and on a shared face whose placed
template starts with a peak pressure far above the others, a chosen placement that lowers it."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from design_scenes import coarse_setup, scene_file
from test_design_gradients import TIGHT
from test_templates import SKETCH_LANDMARKS

from warpmask.commands.choose_placement import choose_placement, placement_for, search_settings
from warpmask.commands.design import design_map_for
from warpmask.commands.placement import LandmarkSource, resized, setup_scene, with_design
from warpmask.design.rigid_placement import PlacementObjective, PlacementSettings, RigidPlacement
from warpmask.design.settings import DesignSettings
from warpmask.geometry.templates import Alignment, CushionSize, TemplateKind, face_frame, sketch
from warpmask.io.scene import SceneError, scene_from_mapping


def _loop(count=20, seed=0):
    rng = np.random.default_rng(seed)
    t = 2.0 * np.pi * np.arange(count) / count
    return np.stack([50 * np.cos(t), 60 * np.sin(t), 5 * np.cos(2 * t)], axis=1) + rng.normal(size=(count, 3))


def test_the_rigid_map_moves_the_loop_rigidly_and_its_chain_rule_matches_differences():
    frame = face_frame(Alignment(normal=(0.0, 0.2, 1.0), up=(0.1, 1.0, 0.0)))
    p0 = _loop()
    rigid = RigidPlacement(p0, frame)
    assert np.allclose(rigid.control_points(np.zeros(6)), p0, atol=1e-12)
    # A shift moves every point by the same vector, along the face frame's axes.
    shift = np.array([1.0, -2.0, 0.5, 0.0, 0.0, 0.0])
    assert np.allclose(rigid.control_points(shift) - p0, shift[:3] @ np.array(frame), atol=1e-12)
    # A tilt keeps every distance between points and the centroid; v / L is the angle.
    v = np.array([0.3, -0.2, 0.1, 4.0, -3.0, 2.0])
    moved = rigid.control_points(v)
    d0 = np.linalg.norm(p0[:, None] - p0[None], axis=2)
    assert np.allclose(np.linalg.norm(moved[:, None] - moved[None], axis=2), d0, atol=1e-10)
    assert np.allclose(moved.mean(axis=0), p0.mean(axis=0) + v[:3] @ np.array(frame), atol=1e-10)
    assert np.allclose(rigid.tilt(v), v[3:] / rigid.radius)
    # A rotation about n alone turns the loop in the coronal plane: the n-coordinates stay.
    turned = rigid.control_points(np.array([0, 0, 0, 0, 0, 5.0]))
    assert np.allclose(turned @ frame[2], p0 @ frame[2], atol=1e-10)
    assert not np.allclose(turned, p0, atol=1e-3)
    # The chain rule of E(p) = a.p + 1/2 b p.p against central differences in v.
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=p0.shape), rng.uniform(0.5, 1.5, size=p0.shape)

    def energy(x):
        p = rigid.control_points(x)
        return float(np.sum(a * p) + 0.5 * np.sum(b * p * p))

    grad = rigid.chain(v, a + b * rigid.control_points(v))
    h = 1e-5
    fd = np.array([(energy(v + h * e) - energy(v - h * e)) / (2 * h) for e in np.eye(6)])
    assert np.allclose(grad, fd, rtol=1e-7, atol=1e-6 * np.abs(fd).max())


def test_sizes_scale_the_template_sketch_about_the_nose_tip():
    lm = SKETCH_LANDMARKS
    medium = sketch(TemplateKind.FULL_FACE, lm, Alignment())
    for size, scale in ((CushionSize.SMALL, 0.9), (CushionSize.LARGE, 1.1)):
        assert np.allclose(sketch(TemplateKind.FULL_FACE, lm, Alignment(size=size)), scale * medium)
    assert CushionSize.MEDIUM.scale == 1.0


@pytest.fixture(scope="module")
def coarse():
    return coarse_setup()


def test_another_size_is_placed_through_the_landmarks_already_read(coarse, monkeypatch):
    """A size's cushion is placed through the set-up's landmarks on its face: reading them again
    would drop those read through a smoothed copy or the face model, and their notes."""
    import warpmask.commands.placement as placement

    def read_again(*args, **kwargs):
        raise AssertionError("the landmarks were read again")

    monkeypatch.setattr(placement, "scene_landmarks", read_again)
    spans = {}
    for size in (CushionSize.SMALL, CushionSize.LARGE):
        other = resized(coarse, size)
        assert other.scene.alignment.size is size
        assert other.face is coarse.face and other.landmarks is coarse.landmarks
        assert other.landmark_source is coarse.landmark_source
        spans[size] = np.ptp(other.design.control_points[:, :2], axis=0) / np.ptp(
            coarse.design.control_points[:, :2], axis=0
        )
        assert other.model.rest_numpy(0).shape == coarse.model.rest_numpy(0).shape
    # The sketch is scaled about the nose tip, then projected onto the face: the loop's width and
    # height scale with it.
    assert np.allclose(spans[CushionSize.SMALL], 0.9, atol=0.01)
    assert np.allclose(spans[CushionSize.LARGE], 1.1, atol=0.01)


def test_a_placed_cushion_keeps_its_face_and_is_never_placed_again(coarse):
    moved = coarse.design.copy(control_points=coarse.design.control_points + np.array([0.0, 1.0, 0.0]))
    placed = with_design(coarse, moved)
    assert placed.design is moved and placed.face is coarse.face and placed.landmarks is coarse.landmarks
    # A given cushion: a failed start is not placed again through the face model over it.
    assert placed.landmark_source is LandmarkSource.NONE
    shift = placed.model.rest_numpy(0) - coarse.model.rest_numpy(0)
    assert np.allclose(shift, [0.0, 1.0, 0.0], atol=1e-9)


def test_the_search_holds_the_frame_force_unless_the_objective_weighs_the_strap_force():
    """Sizes are compared at one frame force, so that a size wins by spreading it, not by
    pressing harder or less; only an objective with the strap force as a term lets it move."""
    placement = PlacementSettings()
    paper = search_settings(DesignSettings(), placement)
    clinical = search_settings(scene_from_mapping(_scene("seal", strap_weight=0.0)).design, placement)
    strap = search_settings(scene_from_mapping(_scene("seal", strap_weight=1.0)).design, placement)
    assert paper.weights.hold_force == clinical.weights.hold_force == placement.hold_force_weight
    assert clinical.weights.seal > 0.0 and strap.weights.hold_force == 0.0


def _scene(objective: str, **design) -> dict:
    return {"face": {"headform": "medium"}, "design": {"objective": objective, **design}}


def test_the_placement_gradient_matches_central_differences(coarse):
    """dE/dv through the adjoint (with the frame force held and the rigid chain rule) against
    central differences of the objective, away from v = 0 so every term moves."""
    settings = search_settings(DesignSettings(), PlacementSettings())
    design_map = design_map_for(coarse.model, settings, TIGHT)
    rigid = RigidPlacement(coarse.design.control_points, face_frame(coarse.scene.alignment))
    objective = PlacementObjective(design_map, rigid, PlacementSettings())
    v = np.array([0.4, -0.3, 0.2, 0.5, -0.4, 0.3])
    base = objective(v, True)
    assert base.valid, base.reason
    assert abs(base.terms[0]["frame_force_N"] / design_map.reference[0]["frame_force_N"] - 1.0) > 1e-3
    h = 1e-4
    for k in range(6):
        e = np.eye(6)[k]
        fd = (objective(v + h * e).objective - objective(v - h * e).objective) / (2 * h)
        assert base.gradient[k] == pytest.approx(fd, rel=1e-4, abs=1e-6 * np.abs(base.gradient).max()), k
    # Beyond the bounds the wall adds a positive term and pushes back.
    far = objective(np.array([8.0, 0, 0, 0, 0, 0]), True)
    inside = objective(np.array([5.9, 0, 0, 0, 0, 0]), True)
    assert far.valid and inside.valid
    assert far.objective - design_map.evaluate(objective.variables(np.array([8.0, 0, 0, 0, 0, 0]))).objective > 0.1
    assert inside.objective == pytest.approx(design_map.evaluate(objective.variables(np.eye(6)[0] * 5.9)).objective)


def test_on_a_face_that_starts_badly_the_chosen_size_and_placement_lower_the_peak_pressure(faces_dir):
    """ict_id07: the placed medium full-face cushion's flap edge digs in beside the nose (peak
    pressure near 3 MPa, against 0.2-0.6 MPa on the other shared faces); the search picks a size
    and placement whose peak pressure is below 1 MPa, with the frame force held."""
    scene = scene_from_mapping(
        {
            "scene": {"name": "ict_id07"},
            "face": {"path": str(faces_dir / "ict_id07_neutral.ply")},
            "cushion": {"template": "full-face"},
        }
    )
    setup = setup_scene(scene, device="cpu")
    stages = []

    def start(s, settings, **kw):
        return design_map_for(s.model, settings, scene.solver, **kw), s

    placement = PlacementSettings(steps=3)
    chosen, choice = choose_placement(setup, scene.design, placement, start, on_stage=stages.append)
    rows = {r["size"]: r for r in choice.rows}
    assert set(rows) == {"small", "medium", "large"}
    start = rows["medium"]["start"]
    assert start["peak_pressure_MPa"] > 2.0  # the bad start this test is about
    best = rows[choice.size]["end"]
    assert best["peak_pressure_MPa"] < 1.0
    assert best["E_leak"] < 0.1 * start["E_leak"]
    assert best["objective"] <= min(r["start"]["objective"] for r in rows.values())
    # The same force pressed, spread: the frame force within 5 % of the medium cushion's.
    assert best["frame_force_N"] == pytest.approx(start["frame_force_N"], rel=0.05)
    assert chosen.scene.alignment.size.value == choice.size
    # Every size was placed through the landmarks read once, on the same face.
    assert chosen.face is setup.face and chosen.landmarks is setup.landmarks
    assert stages[-1].startswith(f"placement: moving the {choice.size}")


def test_the_placement_search_is_on_unless_the_scene_or_the_flag_turns_it_off():
    on = scene_from_mapping({"face": {"headform": "medium"}})
    off = scene_from_mapping({"face": {"headform": "medium"}, "placement": {"enabled": False}})
    assert placement_for(on, None) == PlacementSettings()  # the default: on, as `warpmask design` runs it
    assert placement_for(on, False) is None and placement_for(off, None) is None
    assert placement_for(off, True) == PlacementSettings()  # --place over a scene that turns it off


def test_design_cli_places_before_the_shape_and_reports_it(tmp_path):
    """Every size tried, the best moved, then the shape (a short search: 2 sizes, 2 steps)."""
    scene = scene_file(tmp_path, placement={"sizes": ["medium", "large"], "steps": 2})
    out = tmp_path / "out"
    run = subprocess.run(
        [sys.executable, "-m", "warpmask.cli", "design", str(scene), "--out", str(out), "--steps", "1", "--quiet"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    summary = json.loads((out / "design.json").read_text())
    p = summary["placement"]
    assert [r["size"] for r in p["candidates"]] == ["medium", "large"]
    chosen = next(r for r in p["candidates"] if r["size"] == p["size"])
    assert chosen["end"]["objective"] <= chosen["start"]["objective"]
    assert len(p["translation_mm"]) == 3 and len(p["tilt_rad"]) == 3
    # The design starts from the placed cushion: its initial E_leak is the placement's end.
    assert summary["table1"]["initial_E_leak"] == pytest.approx(chosen["end"]["E_leak"], rel=1e-4)
    assert "placement: " + p["size"] + " size" in run.stdout
    assert "## Size and placement" in (out / "report.md").read_text()
    # --no-place designs the shape from the scene's size as placed: the search's medium start.
    from warpmask.cli import main

    assert (
        main(["design", str(scene), "--out", str(tmp_path / "as_placed"), "--steps", "1", "--quiet", "--no-place"]) == 0
    )
    as_placed = json.loads((tmp_path / "as_placed" / "design.json").read_text())
    assert "placement" not in as_placed
    medium = p["candidates"][0]["start"]
    assert as_placed["table1"]["initial_E_leak"] == pytest.approx(medium["E_leak"], rel=1e-4)


def test_placement_settings_are_checked_in_the_scene():
    base = {"face": {"headform": "medium"}}
    with pytest.raises(SceneError, match=r"\[placement\] sizes = \['huge'\] must be a non-empty list of small"):
        scene_from_mapping({**base, "placement": {"sizes": ["huge"]}})
    with pytest.raises(SceneError, match=r"\[placement\] steps = 0 must be an integer >= 1"):
        scene_from_mapping({**base, "placement": {"steps": 0}})
    with pytest.raises(SceneError, match=r"\[alignment\] size = 'xl'; use one of small, medium, large"):
        scene_from_mapping({**base, "alignment": {"size": "xl"}})
    scene = scene_from_mapping({**base, "placement": {"sizes": ["large"], "max_shift": 3.0}})
    assert scene.placement == replace(PlacementSettings(), sizes=(CushionSize.LARGE,), max_shift=3.0)
    assert scene_from_mapping(base).placement == PlacementSettings()  # on by default
    assert scene_from_mapping({**base, "placement": {"enabled": False}}).placement is None
    with pytest.raises(SceneError, match=r"enabled = false turns the search off, so steps would have no effect"):
        scene_from_mapping({**base, "placement": {"enabled": False, "steps": 3}})
    with pytest.raises(SceneError, match=r"\[placement\] enabled = 'no' must be true or false"):
        scene_from_mapping({**base, "placement": {"enabled": "no"}})
    with pytest.raises(ValueError, match="hold_force_weight must be > 0"):
        PlacementSettings(hold_force_weight=0.0)
