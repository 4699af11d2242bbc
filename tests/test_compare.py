"""The baselines side by side (``warpmask compare``): the inverted-face cushion, the batched
evaluation, failure isolation, the command's outputs, and the fit of the paper's own design."""

from __future__ import annotations

import json

import numpy as np
import pytest
from design_scenes import coarse_setup, scene_file

from warpmask.cli import main
from warpmask.commands.compare import Candidate, evaluate_candidates, inverted_face_design, winners
from warpmask.commands.fit import fit
from warpmask.face.distance import FaceQuery
from warpmask.geometry.cushion import ProfileParam, profile_points
from warpmask.geometry.templates import FLAP_RISE
from warpmask.sim.solver import SolverSettings

SETTINGS = SolverSettings(tolerance=1e-8)


def _placement(setup):
    return setup.placed()


def _flap_depth_spread(design, face):
    """Per key profile: how unevenly the flap is pressed into the skin at rest [mm] (the spread
    of the penetration along the flap, where the skin does not climb past the FLAP_RISE cap)."""
    n = design.normal
    q = design.trajectory(design.key_t)
    dq = design.trajectory(design.key_t, 1)
    dq -= (dq @ n)[:, None] * n
    r1 = np.cross(n[None, :], dq / np.linalg.norm(dq, axis=1, keepdims=True))
    spreads = []
    for k, prm in enumerate(design.key_profiles):
        flap = profile_points(prm, np.linspace(0.5, 1.0, 21))
        points = q[k] + flap[:, :1] * r1[k] + flap[:, 1:] * n
        hit, skin, _ = face.raycast(points + 150.0 * n, np.broadcast_to(-n, points.shape), 450.0)
        assert hit.all()
        depth = (skin - q[k]) @ n - flap[:, 1]
        width = abs(prm[ProfileParam.FLAP_END_X] - prm[ProfileParam.B0_X])
        uncapped = (skin - q[k]) @ n - depth[0] < prm[ProfileParam.B0_Y] + FLAP_RISE * width
        spreads.append(float(np.ptp(depth[uncapped])) if uncapped.sum() > 3 else np.nan)
    return np.array(spreads)


def test_inverted_face_flap_follows_the_skin():
    """The inverted-face cushion's flap lies on the skin pressed in as deep as its ridge, where
    the placed template's flap rises off it (its clearance); both shells can be meshed."""
    setup = coarse_setup()
    face = FaceQuery(setup.face, "cpu")
    baseline = inverted_face_design(setup.design, face)
    placed = _flap_depth_spread(setup.design, face)
    inverted = _flap_depth_spread(baseline, face)
    ok = np.isfinite(placed) & np.isfinite(inverted)
    assert ok.sum() >= setup.design.key_t.size // 2
    assert np.median(inverted[ok]) < 1.0, inverted
    assert np.median(placed[ok]) > 3.0 * np.median(inverted[ok]), (placed, inverted)
    # The rest of the profile is the template's: ridge, wall and connector end.
    keep = [
        ProfileParam.B0_X,
        ProfileParam.B0_Y,
        ProfileParam.WALL_LENGTH,
        ProfileParam.WALL_END_X,
        ProfileParam.WALL_END_Y,
        ProfileParam.FLAP_END_X,
    ]
    np.testing.assert_array_equal(baseline.key_profiles[:, keep], setup.design.key_profiles[:, keep])
    evaluated, topology = evaluate_candidates(
        _placement(setup),
        [Candidate(label="inverted-face", design=baseline, source="test")],
        SETTINGS,
        resolution=setup.scene.resolution,
        material=setup.scene.material,
    )
    assert topology is not None and not evaluated[0].candidate.error


def test_batched_evaluation_equals_separate_fits():
    """Every cushion of the batch gets the measures of its own fit (to 1e-6 relative)."""
    setup = coarse_setup()
    baseline = inverted_face_design(setup.design, FaceQuery(setup.face, "cpu"))
    candidates = [
        Candidate(label="generic", design=setup.design, source="test"),
        Candidate(label="inverted-face", design=baseline, source="test"),
    ]
    results, _ = evaluate_candidates(
        _placement(setup), candidates, SETTINGS, resolution=setup.scene.resolution, material=setup.scene.material
    )
    for r in results:
        alone = fit(coarse_setup() if r.candidate.label == "generic" else _with_design(baseline), SETTINGS)
        assert r.terms["E_leak"] == pytest.approx(alone.measures.e_leak, rel=1e-6)
        assert r.terms["E_comf"] == pytest.approx(alone.measures.e_comf, rel=1e-6)
        assert r.terms["seal_variation"] == pytest.approx(alone.measures.resolved.seal_variation, rel=1e-6)
        assert r.terms["rms_pressure_MPa"] == pytest.approx(alone.measures.resolved.rms_pressure, rel=1e-6)
        assert r.solves[0]["status"] == "converged"
    assert results[0].terms["E_leak"] != pytest.approx(results[1].terms["E_leak"], rel=1e-3)


def _with_design(design):
    from warpmask.commands.placement import setup_scene

    return setup_scene(coarse_setup().scene, design=design)


def test_a_cushion_that_cannot_be_meshed_fails_alone():
    """A shell that folds is recorded with its error; the others are evaluated and win."""
    setup = coarse_setup()
    folded = setup.design.copy(name="folded")
    folded.key_profiles[:, ProfileParam.FLAP_LENGTH] = 40.0  # far past the flap end: the flap doubles back
    candidates = [
        Candidate(label="generic", design=setup.design, source="test"),
        Candidate(label="folded", design=folded, source="test"),
    ]
    results, _ = evaluate_candidates(
        _placement(setup), candidates, SETTINGS, resolution=setup.scene.resolution, material=setup.scene.material
    )
    assert not results[0].candidate.error and results[0].terms["E_leak"] > 0.0
    assert "cannot be meshed" in results[1].candidate.error and not results[1].terms
    assert winners(results) == {
        "E_leak": "generic",
        "E_comf": "generic",
        "seal": None,
    }  # no therapy asked: no seal winner


def test_compare_command_reevaluates_the_design_it_is_given(tmp_path):
    """``warpmask compare --design`` evaluates the given optimised cushion to the measures its
    design run reported, beside the generic and inverted-face cushions; tables and picture."""
    scene = scene_file(tmp_path)
    assert main(["design", str(scene), "--out", str(tmp_path / "d"), "--steps", "3", "--quiet", "--format", "obj"]) == 0
    table = json.loads((tmp_path / "d" / "design.json").read_text())["table1"]
    assert (
        main(
            [
                "compare",
                str(scene),
                "--design",
                str(tmp_path / "d" / "design.json"),
                "--out",
                str(tmp_path / "c"),
                "--quiet",
            ]
        )
        == 0
    )
    summary = json.loads((tmp_path / "c" / "compare.json").read_text())
    by = {c["label"]: c for c in summary["cushions"]}
    assert list(by) == ["generic", "inverted-face", "designed"]
    assert by["designed"]["E_leak"] == pytest.approx(table["optimised_E_leak"], rel=1e-4)
    assert by["designed"]["design_run"] == {"E_leak": table["optimised_E_leak"], "E_comf": table["optimised_E_comf"]}
    assert by["generic"]["E_leak"] == pytest.approx(table["initial_E_leak"], rel=1e-4)
    assert summary["winners"]["E_leak"] == min(by, key=lambda k: by[k]["E_leak"])
    text = (tmp_path / "c" / "compare.md").read_text()
    assert all(f"| {label} |" in text for label in by)
    assert (tmp_path / "c" / "pressure.png").stat().st_size > 10_000


def test_reference_surface_needs_the_papers_data(tmp_path, capsys):
    """A reference surface on a scene without the paper's data is one clear error."""
    mesh = tmp_path / "ref.obj"
    mesh.write_text("v 0 0 0\n")
    assert (
        main(
            [
                "compare",
                str(scene_file(tmp_path)),
                "--out",
                str(tmp_path / "c"),
                "--steps",
                "1",
                "--quiet",
                "--no-plots",
                "--reference-surface",
                str(mesh),
            ]
        )
        == 2
    )
    assert "paper_data" in capsys.readouterr().err


def test_the_papers_design_is_fitted_closely(maskdesign_dir):
    """Our swept surface fitted to the paper's shipped face1 design lies within 0.15 mm RMS of
    its mesh, and its shell can be meshed."""
    from warpmask.commands.compare import reference_candidate
    from warpmask.face.mesh import load_face
    from warpmask.sim.model import ModelBuilder

    face = load_face(maskdesign_dir / "data" / "human_face" / "face1.obj")
    c = reference_candidate(
        maskdesign_dir, FaceQuery(face, "cpu"), maskdesign_dir / "output" / "custom_cushion_surface.obj", thickness=3.0
    )
    assert c.fit_error_mm["surface_rms"] < 0.15 and c.fit_error_mm["surface_max"] < 1.5, c.fit_error_mm
    builder = ModelBuilder()
    builder.add_cushion(c.design, builder.add_face(face))
    assert builder.finalize().tet_count > 0


def _generic_and_lower():
    """The coarse set-up and two cushions: its own and one whose ridge sits 0.5 mm deeper."""
    setup = coarse_setup()
    other = setup.design.copy(name="lower ridge")
    other.key_profiles[:, ProfileParam.B0_Y] -= 0.5
    return setup, [
        Candidate(label="generic", design=setup.design, source="test"),
        Candidate(label="lower", design=other, source="test"),
    ]


def test_fair_protocol_holds_the_strap_force_and_finds_the_sealing_one():
    """The fair protocol solves every cushion from rest at the same strap force (its contact
    carries that force; a deeper ridge is held further back) and at the
    least strap force that seals the target (the same force the seal search finds, and a sealed
    equilibrium there); the soft layer spreads the same force over more area at a lower peak.
    With the therapy conditions every cushion also gets its seal columns; the seal winner is the
    one of least finite sealing strap force."""
    from warpmask.commands.compare import compare_markdown, fair_winners, protocol_faces
    from warpmask.therapy.protocol import EQUAL_STRAP, SEALING_STRAP
    from warpmask.therapy.settings import TherapySettings

    setup, candidates = _generic_and_lower()
    therapy = TherapySettings(pressure=4.0, seal_target=4.0, bisections=3, compare_strap_force=15.0)
    faces = protocol_faces(None)
    results, _ = evaluate_candidates(
        _placement(setup),
        candidates,
        SETTINGS,
        resolution=setup.scene.resolution,
        material=setup.scene.material,
        therapy=therapy,
        protocol_faces=tuple(faces.items()),
    )
    assert set(faces) == {"rigid face", "soft tissue"}
    offsets = {}
    for r in results:
        for face in faces:
            equal = r.fair[face][EQUAL_STRAP]
            assert equal["error"] is None, equal
            assert equal["strap_force_N"] == 15.0 and equal["air_pressure_cmH2O"] == 0.0
            assert equal["solves"][0]["status"] == "converged"
            assert 0.0 <= equal["seal_pressure_cmH2O"] <= therapy.seal_pressure_max
            assert equal["leak_L_per_min"] >= 0.0
            offsets[r.candidate.label, face] = equal["frame_offset_mm"][0]
        rigid, soft = r.fair["rigid face"][EQUAL_STRAP], r.fair["soft tissue"][EQUAL_STRAP]
        # No air, and on the rigid face only the contact surface touches: its summed contact force
        # carries the strap (at least its axial part; displacement control would carry ~10x more).
        assert 15.0 * (1.0 - 2.0 * therapy.strap_tolerance) <= rigid["total_force_N"] < 2.0 * 15.0
        assert soft["max_pressure_MPa"] < rigid["max_pressure_MPa"]
        assert soft["contact_area_mm2"] > rigid["contact_area_mm2"]
        sealing = r.fair["rigid face"][SEALING_STRAP]
        assert sealing["strap_force_N"] == r.therapy["least_sealing_strap_force_N"]
        if np.isfinite(sealing["strap_force_N"]):
            assert sealing["error"] is None and sealing["air_pressure_cmH2O"] == 4.0
        else:
            assert "seals" in sealing["error"]
    for r in results:
        t = r.therapy
        assert 0.0 <= t["highest_sealed_pressure_cmH2O"] <= therapy.seal_pressure_max
        assert t["least_sealing_strap_force_N"] > 0.0
        assert len(t["per_expression"][0]["seal"]["margin_along_trajectory_MPa"]) == setup.scene.resolution.n_t
    finite = {
        r.candidate.label: r.therapy["least_sealing_strap_force_N"]
        for r in results
        if np.isfinite(r.therapy["least_sealing_strap_force_N"])
    }
    assert winners(results)["seal"] == (min(finite, key=finite.get) if finite else None)
    for face in faces:
        # The lower ridge sits 0.5 mm deeper in the skin: the strap holds it back, by less than
        # 0.5 mm because the rest of the cushion is unchanged.
        assert 0.0 < offsets["generic", face] - offsets["lower", face] < 0.55, offsets
        w = fair_winners(results, face)
        e = {r.candidate.label: r.fair[face][EQUAL_STRAP]["E_leak"] for r in results}
        assert w[EQUAL_STRAP + ":E_leak"] == min(e, key=e.get)
    summary = {
        "scene": "coarse",
        "protocols": {"fair_faces": {k: None if v is None else v.to_mapping() for k, v in faces.items()}},
        "fair_winners": {face: fair_winners(results, face) for face in faces},
        "therapy": therapy.to_mapping(),
        "winners": winners(results),
        "cushions": [
            {"label": r.candidate.label, "fair": r.fair, "solves": r.solves, "error": None, **r.terms} for r in results
        ],
    }
    text = compare_markdown(summary)
    assert "## Fair protocol on the rigid face" in text and "## Fair protocol on the soft tissue" in text
    assert "Equal displacement (the paper's protocol)" in text
