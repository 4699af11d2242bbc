"""The casting mould (``warpmask mould``): watertight pieces that fill the block, each released
along its own direction past the pieces still in place with no undercut (rays and swept volumes),
and a clear error for a flap that is no height field."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from designs import oval_design

from warpmask.cli import main
from warpmask.geometry.cushion import ProfileParam
from warpmask.mould.build import build_mould
from warpmask.mould.checks import Release, release_check, solid_report, volume_balance
from warpmask.mould.model import MouldSettings, Piece
from warpmask.mould.solids import SWEEP_RADIUS_MM, MouldError

pytest.importorskip("manifold3d")

#: The simulated sampling (11 x 50): a coarse shell keeps the booleans to a few seconds.
COARSE = MouldSettings(profile_samples=11, trajectory_samples=50)


@pytest.fixture(scope="module")
def mould():
    return build_mould(oval_design(), COARSE)


NAMES = ["core", "plug"] + [f"key_{i}" for i in range(1, 5)] + [f"corner_{i}" for i in range(1, 5)] + ["left", "right"]


def test_pieces_are_watertight_solids_that_fill_the_block_without_overlap(mould):
    assert [p.name for p in mould.pieces] == NAMES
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
    assert 0.97 * balance["block_mm3"] < filled < balance["block_mm3"]
    # The oval is symmetric about the split plane (x = 0): so are the halves, the keys on +-e1
    # and the corners on either side (the channels are on the plane).
    v = balance["pieces_mm3"]
    assert v["left"] == pytest.approx(v["right"], rel=0.01)
    side = {p.name: np.sign(p.direction @ mould.rotation[0]) for p in mould.pieces}
    keys = sorted(v[p.name] for p in mould.pieces_of(Piece.KEY) if side[p.name] != 0)
    assert len(keys) == 2 and keys[0] == pytest.approx(keys[1], rel=0.01)
    corners = mould.pieces_of(Piece.CORNER)
    for a in corners:
        mirror = [
            b
            for b in corners
            if side[b.name] == -side[a.name]
            and abs(b.direction @ mould.rotation[1] - a.direction @ mould.rotation[1]) < 0.02
        ]
        assert len(mirror) == 1 and v[mirror[0].name] == pytest.approx(v[a.name], rel=0.01), a.name


def test_every_piece_releases_past_the_pieces_still_in_place(mould):
    core = mould.piece(Piece.CORE)
    assert np.allclose(core.direction, -mould.design.normal) and np.allclose(
        mould.piece(Piece.LEFT).direction, mould.design.normal
    )
    for p in mould.pieces:
        check = release_check(mould, p)
        assert check.status is Release.CLEAN and check.samples > 20, (p.name, check)
        assert check.obstacles == [q.name for q in mould.after(p)]
    # The ring's pieces come off toward the centre, tilted from n by ring_tilt.
    for p in mould.pieces_of(Piece.KEY) + mould.pieces_of(Piece.CORNER):
        assert p.direction @ mould.design.normal == pytest.approx(np.cos(np.radians(COARSE.ring_tilt)))


def test_a_wrong_direction_or_order_is_caught(mould):
    core, plug, left = mould.piece(Piece.CORE), mould.piece(Piece.PLUG), mould.piece(Piece.LEFT)
    key, corner = mould.piece(Piece.KEY), mould.piece(Piece.CORNER)
    wrong = release_check(mould, core, direction=mould.design.normal)
    assert wrong.status is Release.BLOCKED and wrong.blocked_area > 0.5 * wrong.area
    # Straight up, a key runs into the wall's bulge above it: the chamber is bottle-shaped.
    up = release_check(mould, key, direction=mould.design.normal)
    assert up.status is not Release.CLEAN and up.undercut_volume > 1.0
    # Sideways, a half runs into the cushion.
    sideways = release_check(mould, left, direction=mould.rotation[0])  # e1
    assert sideways.status is Release.BLOCKED and sideways.undercut_volume > 100.0
    # Out of order: a corner cannot leave while the keys beside it are in place, nor a key
    # while the plug is.  Only the rays against the pieces see this (the cushion does not block).
    early = release_check(mould, corner, obstacles=mould.pieces_of(Piece.KEY))
    assert (
        early.status is not Release.CLEAN
        and early.blocked_area > 10.0
        and early.undercut_volume == pytest.approx(0.0, abs=1.0)
    )
    assert release_check(mould, key, obstacles=[plug]).blocked_area > 10.0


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
    with pytest.raises(MouldError, match="lips"):
        MouldSettings(wall=4.0, key_radius=1.0, lip=3.5)
    with pytest.raises(MouldError, match="ring_tilt"):
        MouldSettings(ring_tilt=90.0)


def test_an_opening_too_small_for_the_ring_is_a_clear_error():
    with pytest.raises(MouldError, match="ring_width"):
        build_mould(oval_design(), MouldSettings(profile_samples=11, trajectory_samples=50, ring_width=45.0))


def test_cli_writes_the_pieces_and_the_report(tmp_path, capsys):
    design = tmp_path / "design"
    design.mkdir()
    (design / "design.json").write_text(json.dumps({"design": oval_design().to_mapping()}))
    out = tmp_path / "mould"
    assert (
        main(
            [
                "mould",
                str(design),
                "--out",
                str(out),
                "--profile-samples",
                "11",
                "--trajectory-samples",
                "50",
                "--clearance",
                "0.3",
            ]
        )
        == 0
    )
    assert "volume balance" in capsys.readouterr().out
    report = json.loads((out / "mould.json").read_text())
    assert report["valid"] and report["units"]["volume"] == "mm^3" and report["settings"]["clearance"] == 0.3
    assert [p["name"] for p in report["pieces"]] == NAMES and [p["order"] for p in report["pieces"]] == list(
        range(1, 13)
    )
    assert all(p["release"]["status"] == "clean" for p in report["pieces"])
    for p in report["pieces"]:
        mesh = trimesh.load(out / f"mould_{p['name']}.stl")
        assert mesh.is_watertight and mesh.volume == pytest.approx(p["volume_mm3"], rel=1e-4)
    assert (out / "mould.md").read_text().startswith("# Mould for oval")
    assert main(["mould", str(tmp_path), "--out", str(out)]) == 2  # no design.json there
    assert "no design.json" in capsys.readouterr().err


def test_without_clearance_the_pieces_still_fill_the_block():
    # No gaps at all: the pieces touch, and block = cavity + pieces + channels exactly.
    mould = build_mould(oval_design(), MouldSettings(profile_samples=11, trajectory_samples=50, clearance=0.0))
    balance = volume_balance(mould)
    assert balance["balanced"] and balance["disjoint"], balance
    channels = balance["void_mm3"]
    assert 0 < channels < 0.01 * balance["block_mm3"]
