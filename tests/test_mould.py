"""The casting mould (``warpmask mould``): watertight pieces that fill the block, each released
along its own direction (checked by rays), and a clear error for a flap that is no height field."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from designs import oval_design
from warpmask.cli import main
from warpmask.cushion import ProfileParam
from warpmask.mould import SWEEP_RADIUS_MM, MouldError, MouldSettings, Piece, build_mould
from warpmask.mould_checks import Release, release_check, solid_report, volume_balance

pytest.importorskip("manifold3d")

#: The simulated sampling (11 x 50): a coarse shell keeps the booleans to a few seconds.
COARSE = MouldSettings(profile_samples=11, trajectory_samples=50)


@pytest.fixture(scope="module")
def mould():
    return build_mould(oval_design(), COARSE)


def test_pieces_are_watertight_solids_that_fill_the_block_without_overlap(mould):
    assert [p.piece for p in mould.pieces] == [Piece.CORE, Piece.LEFT, Piece.RIGHT]
    for p in mould.pieces:
        report = solid_report(p)
        assert report["watertight"] and report["components"] == 1, (p.name, report)
        assert report["volume_mm3"] > 0 and report["mesh_volume_mm3"] == pytest.approx(report["volume_mm3"], rel=1e-6)
    balance = volume_balance(mould)
    assert balance["balanced"] and balance["disjoint"], balance
    # Independently of the void solid: the pieces and the cushion fill the block but for the
    # channels and gaps, a small part of it.
    filled = balance["cushion_mm3"] + sum(balance["pieces_mm3"].values())
    # The cavity is the cushion grown by at most the sweeps' radius all over.
    assert 0 < balance["cavity_growth_mm3"] < SWEEP_RADIUS_MM * mould.cushion.surface_area()
    assert 0.98 * balance["block_mm3"] < filled < balance["block_mm3"]
    # The halves mirror each other (the oval is symmetric about the split plane).
    assert balance["pieces_mm3"]["left"] == pytest.approx(balance["pieces_mm3"]["right"], rel=0.01)


def test_each_piece_releases_along_its_direction_and_a_wrong_one_is_an_undercut(mould):
    core, left, right = (mould.piece(p) for p in Piece)
    assert np.allclose(core.direction, -mould.design.normal) and np.allclose(left.direction, mould.design.normal)
    clean = release_check(mould, core)
    assert clean.status is Release.CLEAN and clean.blocked == 0 and clean.samples > 50
    for half in (left, right):
        check = release_check(mould, half)
        assert check.status is not Release.BLOCKED, check
        assert check.mean_depth < mould.design.thickness  # the wall's bulge: the silicone flexes less than a wall
    wrong = release_check(mould, core, direction=mould.design.normal)
    assert wrong.status is Release.BLOCKED and wrong.blocked_area > 0.5 * wrong.area
    sideways = release_check(mould, left, direction=[1.0, 0.0, 0.0])
    assert sideways.status is Release.BLOCKED and sideways.undercut_volume > 10 * release_check(mould, left).undercut_volume


def test_channels_lead_from_the_cavity_out_of_the_top(mould):
    top = mould.block.bounding_box()[5]
    kinds = [c.kind.value for c in mould.channels]
    assert kinds.count("pour") == 1 and kinds.count("vent") >= 2
    for c in mould.channels:
        assert (c.end - c.start) @ mould.design.normal > 0 and c.end @ mould.design.normal > top


def test_a_flap_that_is_not_a_height_field_is_a_clear_error():
    design = oval_design()
    p = design.key_profiles
    # Bend every flap back past its middle control point (gently, so the shell does not fold):
    # it curls over its own face side.
    p[:, ProfileParam.FLAP_LENGTH] = 10.0
    mid = p[:, ProfileParam.B0_X] - p[:, ProfileParam.FLAP_LENGTH] * np.cos(p[:, ProfileParam.THETA])
    p[:, ProfileParam.FLAP_END_X] = mid + 2.0
    p[:, ProfileParam.FLAP_END_Y] = 8.0
    with pytest.raises(MouldError, match="not a height field along n where the core forms it"):
        build_mould(design, COARSE)


def test_settings_are_checked():
    with pytest.raises(MouldError, match="trajectory_samples"):
        MouldSettings(trajectory_samples=70)
    with pytest.raises(MouldError, match="wall"):
        MouldSettings(wall=3.0, key_radius=1.5)


def test_cli_writes_the_pieces_and_the_report(tmp_path, capsys):
    design = tmp_path / "design"
    design.mkdir()
    (design / "design.json").write_text(json.dumps({"design": oval_design().to_mapping()}))
    out = tmp_path / "mould"
    assert main(["mould", str(design), "--out", str(out), "--profile-samples", "11", "--trajectory-samples", "50", "--clearance", "0.3"]) == 0
    assert "volume balance" in capsys.readouterr().out
    report = json.loads((out / "mould.json").read_text())
    assert report["valid"] and report["units"]["volume"] == "mm^3" and report["settings"]["clearance"] == 0.3
    assert [p["name"] for p in report["pieces"]] == ["core", "left", "right"]
    for p in report["pieces"]:
        mesh = trimesh.load(out / f"mould_{p['name']}.stl")
        assert mesh.is_watertight and mesh.volume == pytest.approx(p["volume_mm3"], rel=1e-4)
    assert (out / "mould.md").read_text().startswith("# Mould for oval")
    assert main(["mould", str(tmp_path), "--out", str(out)]) == 2  # no design.json there
    assert "no design.json" in capsys.readouterr().err
