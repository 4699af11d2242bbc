"""The command line: help on every subcommand; `mesh` writes a documented tet mesh and a watertight shell."""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from warpmask.cli import build_parser, main
from warpmask.geometry.tetmesh import face_usage, tet_volumes

NPZ_KEYS = {
    "nodes",
    "tets",
    "node_ijk",
    "fixed",
    "surface_grid",
    "contact_faces",
    "boundary_faces",
    "resolution",
    "thickness_mm",
}


def test_help_on_every_subcommand(capsys):
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    assert {"mesh", "scenes"} <= set(commands)
    for name in [None, *commands]:
        with pytest.raises(SystemExit) as info:
            main(["--help"] if name is None else [name, "--help"])
        assert info.value.code == 0
        assert "usage: warpmask" in capsys.readouterr().out


def _check_outputs(out):
    report = json.loads((out / "mesh.json").read_text())
    mesh = np.load(out / "tetmesh.npz")
    assert set(mesh.files) == NPZ_KEYS
    nodes, tets = mesh["nodes"], mesh["tets"]
    n_u, n_t, n_h = mesh["resolution"]
    assert nodes.shape == (n_u * n_t * n_h, 3) and tets.shape == (5 * (n_u - 1) * n_t * (n_h - 1), 4)
    assert tet_volumes(nodes, tets).min() > 0.0
    assert set(np.unique(face_usage(tets))) == {1, 2}
    assert mesh["fixed"].sum() == n_t * n_h
    assert report["tets"] == len(tets) and report["rest_volume_min_mm3"] > 0.0
    for stem in ("cushion_shell", "cushion_surface"):
        m = trimesh.load(out / f"{stem}.stl", process=True)
        assert len(m.faces) > 0
    shell = trimesh.load(out / "cushion_shell.stl")
    assert shell.is_watertight and shell.volume > 0.0
    return report


def test_mesh_on_the_default_scene(tmp_path, capsys):
    assert main(["mesh", "default", "--out", str(tmp_path), "--format", "stl", "ply"]) == 0
    report = _check_outputs(tmp_path)
    assert (tmp_path / "cushion_shell.ply").is_file()
    assert report["cushion"] == "full-face" and report["landmarks_mm"] is not None
    # The rest cushion's ridge sits behind the skin (the fit will push it out).
    assert report["ridge_signed_distance_mm"]["max"] < 0.5
    assert "tets" in capsys.readouterr().out


def test_mesh_on_face1_with_the_paper_generic_cushion(tmp_path, maskdesign_dir):
    assert main(["mesh", "face1_paper_generic", "--out", str(tmp_path)]) == 0
    report = _check_outputs(tmp_path)
    assert report["tets"] == 2500


def test_bad_scene_is_a_clear_error_not_a_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[face]\nheadform = "medium"\n[material]\nyoung = 1.11e6\n')
    # From tmp_path, so the installed package is imported rather than the source folder.
    proc = subprocess.run(
        [sys.executable, "-m", "warpmask.cli", "mesh", str(bad), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    assert "error:" in proc.stderr and "MPa" in proc.stderr and "Traceback" not in proc.stderr


FIT_NPZ_KEYS = {
    "rest",
    "deformed",
    "tets",
    "fixed",
    "face_vertices",
    "face_triangles",
    "young",
    "poisson",
    "material_model",
    "contact_weight",
    "contact_weights",
    "contact_grid",
    "contact_grid_origin",
    "contact_grid_spacing",
    "contact_grid_exact_mm",
    "contact_rim_value",
    "load",
    "surface_grid",
    "forces",
}


def test_fit_on_the_default_scene_writes_the_documented_files(tmp_path):
    assert main(["fit", "default", "--out", str(tmp_path), "--dump"]) == 0
    report = json.loads((tmp_path / "fit.json").read_text())
    assert report["solve"]["status"] == "converged"
    assert report["solve"]["relative_residual"] <= 1e-6
    assert report["measures"]["status"] == "contact" and report["measures"]["E_comf"] > 0.0
    dump = np.load(tmp_path / "fit.npz")
    assert set(dump.files) == FIT_NPZ_KEYS
    n = len(dump["rest"])
    assert dump["deformed"].shape == dump["forces"].shape == (n, 3)
    assert dump["surface_grid"].shape == (50, 11) and dump["fixed"].sum() == 100
    assert float(dump["contact_weight"]) == report["solver"]["contact_weight_N_per_mm"]
    # Fixed nodes stay at rest; the forces are -K u, so they balance at the free non-contact nodes.
    assert np.allclose(dump["deformed"][dump["fixed"]], dump["rest"][dump["fixed"]])
    from test_elastic import assemble_stiffness

    k = assemble_stiffness(dump["rest"], dump["tets"], float(dump["young"]), float(dump["poisson"]))
    u = (dump["deformed"] - dump["rest"]).ravel()
    assert np.allclose(dump["forces"].ravel(), -k @ u, atol=1e-8)
    ply = trimesh.load(tmp_path / "deformed.ply", process=False)
    pressure = np.asarray(ply.metadata["_ply_raw"]["vertex"]["data"]["pressure"])
    assert pressure.shape == (n,) and pressure.max() > 0.0 and np.isfinite(pressure).all()


def test_a_scan_in_metres_is_scaled_with_a_note_and_the_scale_recorded(tmp_path, capsys):
    from warpmask.face.headform import HeadformSize, make_headform

    face = make_headform(HeadformSize.MEDIUM)
    path = tmp_path / "scan_in_metres.ply"
    trimesh.Trimesh(face.vertices * 1e-3, face.triangles, process=False).export(path)
    scene = tmp_path / "scene.toml"
    scene.write_text(f'[face]\npath = "{path.name}"\n[discretisation]\nn_u = 5\nn_t = 16\nn_h = 2\n')
    assert main(["fit", str(scene), "--out", str(tmp_path / "fit"), "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "warpmask: note: " in err and "scan_in_metres.ply" in err and "in metres: scaled by 1000" in err
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fit["face_scale_to_mm"] == 1000.0 and "metres" in fit["face_unit_note"]
    assert fit["solve"]["status"] == "converged"
    assert main(["fit", str(scene), "--out", str(tmp_path / "quiet"), "--device", "cpu", "--quiet"]) == 0
    assert "note" not in capsys.readouterr().err


def test_a_fit_that_stops_short_over_a_hole_in_the_scan_says_where_the_skin_is_missing(tmp_path, capsys):
    from warpmask.face.headform import HeadformSize, make_headform

    face = make_headform(HeadformSize.MEDIUM)
    v, t = face.vertices, face.triangles
    cheek = v[np.argmin(np.linalg.norm(v - [-30.0, -15.0, -20.0], axis=1))]  # on the cushion's path
    keep = ~(np.linalg.norm(v - cheek, axis=1) < 10.0)[t].any(axis=1)
    for name, tris in (("holed", t[keep]), ("whole", t)):
        trimesh.Trimesh(v, tris, process=False).export(tmp_path / f"{name}.ply")
        scene = tmp_path / f"{name}.toml"
        # One Newton step: the fit stops short, as where a cushion's edge catches on a hole's rim.
        scene.write_text(
            f'[face]\npath = "{name}.ply"\n[discretisation]\nn_u = 5\nn_t = 16\nn_h = 2\n'
            "[solver]\nnewton_iterations = 1\n"
        )
        assert main(["fit", str(scene), "--out", str(tmp_path / name), "--device", "cpu", "--quiet"]) == 0
        assert json.loads((tmp_path / name / "fit.json").read_text())["solve"]["status"] == "not-converged"
        err = capsys.readouterr().err
        if name == "holed":
            assert "holed.ply: the scan ends under the cushion: a hole about 2" in err and "fill the hole" in err
        else:
            assert "the scan ends" not in err
