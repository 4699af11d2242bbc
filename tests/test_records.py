"""Records of fits and designs: the Rerun recording (read back with Rerun's own reader), the USD
stage (opened with pxr, validated with USD's validators), the PNG plots and report.md."""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np
import pytest
import trimesh
from design_scenes import scene_file

from warpmask.cli import main
from warpmask.records.frame import NO_CONTACT_COLOUR, PRESSURE_RAMP, nice_ceiling, pressure_colours

rr_chunk = pytest.importorskip("rerun.chunk")
pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom, UsdValidation  # noqa: E402


def _read_rrd(path):
    """{entity path: [record batch, ...]} of the first recording in ``path``, and its blueprints."""
    reader = rr_chunk.RrdReader(path)
    chunks = defaultdict(list)
    for chunk in reader.store().stream():
        chunks[chunk.entity_path].append((chunk.is_static, chunk.to_record_batch()))
    return chunks, reader.blueprints()


def _steps(batches, column=None):
    """The step values of the rows (that have ``column``) of an entity's chunks, sorted (the
    recording's batcher may write a later step's chunk first; the viewer orders by the timeline)."""
    steps = []
    for static, batch in batches:
        if column is None or column in batch.schema.names:
            steps += [None] * batch.num_rows if static else batch.column("step").to_pylist()
    return sorted(steps, key=lambda s: -1 if s is None else s)


def _scalars(batches):
    """{step: value} of a Scalars entity."""
    out = {}
    for _, batch in batches:
        for step, value in zip(batch.column("step").to_pylist(), batch.column("Scalars:scalars").to_pylist()):
            out[step] = value[0]
    return out


def _validation_errors(stage):
    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    return [f"{e.GetName()}: {e.GetMessage()}" for e in context.Validate(stage)]


@pytest.fixture(scope="module")
def default_design(tmp_path_factory):
    """`warpmask design default` for two steps with every record and the plots."""
    out = tmp_path_factory.mktemp("default_design")
    argv = [
        "design",
        "default",
        "--out",
        str(out),
        "--steps",
        "2",
        "--quiet",
        "--rerun",
        str(out / "design.rrd"),
        "--usd",
        str(out / "design.usda"),
        "--plots",
    ]
    assert main(argv) == 0
    return out, json.loads((out / "design.json").read_text())


def test_rerun_recording_of_a_design(default_design):
    out, data = default_design
    steps = data["steps"]
    assert steps == 2
    chunks, blueprints = _read_rrd(out / "design.rrd")
    assert blueprints, "the recording carries a default blueprint"
    expected = {
        "/world/face",
        "/world/cushion/rest",
        "/world/cushion/deformed",
        "/world/cushion/connector",
        "/world/cushion/contact_force",
        "/legend",
    }
    expected |= {f"/terms/{k}" for k in ("E_leak", "E_comf", "E_regu", "objective", "volume", "offset")}
    expected |= {f"/margins/{k}" for k in data["optimised"]["designs"][0]["margins"]}
    expected |= {"/solve/relative_residual", "/solve/max_penetration_mm", "/profiles/force_sum", "/profiles/area_sum"}
    assert expected <= set(chunks), sorted(expected - set(chunks))
    assert all(static for static, _ in chunks["/world/face"])
    # One frame per step; the topology once, then positions and colours only.
    deformed = chunks["/world/cushion/deformed"]
    assert _steps(deformed, "Mesh3D:vertex_positions") == list(range(steps + 1))
    assert _steps(deformed, "Mesh3D:vertex_colors") == list(range(steps + 1))
    assert _steps(deformed, "Mesh3D:triangle_indices") == [0]
    assert _steps(chunks["/world/cushion/rest"], "Mesh3D:triangle_indices") == [0]
    # The time series are the history of design.json.
    leak = _scalars(chunks["/terms/E_leak"])
    assert sorted(leak) == list(range(steps + 1))
    for row in data["history"]:
        assert leak[row["step"]] == pytest.approx(row["terms"][0]["E_leak"], rel=1e-12)
    residual = _scalars(chunks["/solve/relative_residual"])
    assert residual[steps] == pytest.approx(data["optimised"]["designs"][0]["solve"]["relative_residual"], rel=1e-12)
    # The last frame's positions are the optimised equilibrium of deformed.ply.
    ply = trimesh.load(out / "deformed.ply", process=False)
    last = [b for _, b in deformed if "Mesh3D:vertex_positions" in b.schema.names][-1]
    positions = np.asarray(last.column("Mesh3D:vertex_positions").to_pylist()[-1], dtype=float)
    assert positions.shape == ply.vertices.shape  # every node of this two-layer shell is on its boundary
    assert np.abs(positions - ply.vertices).max() < 1e-4
    # Contact forces push the cushion off the face, along +Z (out of the face).
    _, arrows = chunks["/world/cushion/contact_force"][-1]
    vectors = np.asarray(arrows.column("Arrows3D:vectors").to_pylist()[-1], dtype=float)
    total = vectors.sum(axis=0)
    assert len(vectors) > 50 and total[2] > 3.0 * np.abs(total[:2]).max()


def test_usd_stage_of_a_design(default_design):
    out, data = default_design
    steps = data["steps"]
    stage = Usd.Stage.Open(str(out / "design.usda"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.001)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, steps)
    assert stage.GetPrimAtPath("/World/Face").IsA(UsdGeom.Mesh)
    assert stage.GetPrimAtPath("/World/Cushion/Connector").IsA(UsdGeom.Points)
    deformed = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cushion/Deformed"))
    rest = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cushion/Rest"))
    assert deformed and rest
    assert list(deformed.GetPointsAttr().GetTimeSamples()) == list(range(steps + 1))
    assert list(rest.GetPointsAttr().GetTimeSamples()) == list(range(steps + 1))
    pressure = UsdGeom.PrimvarsAPI(deformed).GetPrimvar("pressure")
    colour = deformed.GetDisplayColorPrimvar()
    assert pressure.GetInterpolation() == colour.GetInterpolation() == UsdGeom.Tokens.vertex
    counts = np.asarray(deformed.GetFaceVertexCountsAttr().Get())
    assert (counts == 3).all()
    for step in range(steps + 1):
        n = len(deformed.GetPointsAttr().Get(step))
        assert len(pressure.Get(step)) == len(colour.Get(step)) == n
        assert np.asarray(deformed.GetFaceVertexIndicesAttr().Get()).max() == n - 1
    # The last step is the optimised equilibrium and its pressure.
    ply = trimesh.load(out / "deformed.ply", process=False)
    ply_pressure = np.asarray(ply.metadata["_ply_raw"]["vertex"]["data"]["pressure"])
    assert np.abs(np.asarray(deformed.GetPointsAttr().Get(steps)) - ply.vertices).max() < 1e-4
    assert np.allclose(np.asarray(pressure.Get(steps)), ply_pressure, rtol=1e-6, atol=1e-9)
    assert _validation_errors(stage) == []


def test_usd_validation_is_not_vacuous(tmp_path):
    # The same validators flag a stage without the metadata we set.
    stage = Usd.Stage.CreateNew(str(tmp_path / "bare.usda"))
    UsdGeom.Mesh.Define(stage, "/Mesh")
    assert _validation_errors(stage)


def test_plots_and_report_of_a_design(default_design):
    import matplotlib.image

    out, data = default_design
    for name in ("terms.png", "trajectory.png", "pressure.png"):
        image = matplotlib.image.imread(out / name)
        assert image.shape[0] > 200 and image.shape[1] > 300
        assert image[..., :3].std() > 0.05, f"{name} is blank"
        assert data["files"][f"plot_{name[:-4]}"].endswith(name)
    report = (out / "report.md").read_text()
    assert f"{data['table1']['optimised_E_leak']:.4g}" in report
    assert "![pressure](pressure.png)" in report and "**Valid**" in report
    # Each term's change to one decimal, and the total contact force's change beside the measures.
    a, b = (data[k]["designs"][0]["terms"] for k in ("initial", "optimised"))
    (row,) = [line for line in report.splitlines() if line.startswith("| E_leak |")]
    assert row.endswith(f"| {100.0 * (b['E_leak'] / a['E_leak'] - 1.0):+.1f} % |"), row
    t = data["table1"]
    change = 100.0 * (t["optimised_total_force_N"] / t["initial_total_force_N"] - 1.0)
    assert f"the total contact force changed by {change:+.1f} %" in report
    assert data["files"]["rerun"].endswith("design.rrd") and data["files"]["usd"].endswith("design.usda")


def test_fit_records_one_frame(tmp_path):
    scene = scene_file(tmp_path)
    out = tmp_path / "fit"
    assert (
        main(["fit", str(scene), "--out", str(out), "--rerun", str(out / "fit.rrd"), "--usd", str(out / "fit.usdc")])
        == 0
    )
    chunks, _ = _read_rrd(out / "fit.rrd")
    assert _steps(chunks["/world/cushion/deformed"]) == [0]
    fit = json.loads((out / "fit.json").read_text())
    assert _scalars(chunks["/terms/E_leak"])[0] == pytest.approx(fit["measures"]["E_leak"], rel=1e-12)
    assert "/margins/convexity" not in chunks  # a fit has no design constraints
    stage = Usd.Stage.Open(str(out / "fit.usdc"))
    assert list(stage.GetAttributeAtPath("/World/Cushion/Deformed.points").GetTimeSamples()) == [0.0]
    assert _validation_errors(stage) == []
    assert fit["files"]["usd"].endswith("fit.usdc")


def test_multi_expression_records_every_face(tmp_path):
    from warpmask.face.headform import HeadformSize, make_headform

    face = make_headform(HeadformSize.MEDIUM)
    trimesh.Trimesh(face.vertices + [0.0, 0.0, 0.8], face.triangles, process=False).export(tmp_path / "closer.ply")
    scene = scene_file(tmp_path, expressions={"paths": [str(tmp_path / "closer.ply")], "weights": [1.0, 1.0]})
    out = tmp_path / "multi"
    assert (
        main(
            [
                "design",
                str(scene),
                "--out",
                str(out),
                "--steps",
                "1",
                "--quiet",
                "--rerun",
                str(out / "d.rrd"),
                "--usd",
                str(out / "d.usd"),
            ]
        )
        == 0
    )
    chunks, _ = _read_rrd(out / "d.rrd")
    for k in (0, 1):
        assert f"/world/expression_{k}/face" in chunks and f"/terms/expression_{k}/E_leak" in chunks
        assert _steps(chunks[f"/world/expression_{k}/cushion/deformed"], "Mesh3D:vertex_positions") == [0, 1]
    stage = Usd.Stage.Open(str(out / "d.usd"))
    a = np.asarray(stage.GetAttributeAtPath("/World/Expression_0/Cushion/Deformed.points").Get(1))
    b = np.asarray(stage.GetAttributeAtPath("/World/Expression_1/Cushion/Deformed.points").Get(1))
    assert a.shape == b.shape and np.abs(a - b).max() > 0.1  # two faces, two equilibria


@pytest.mark.parametrize(
    "flag, name, message",
    [("--usd", "stage.obj", "suffixes .usd, .usda, .usdc"), ("--rerun", "run.usd", "a .rrd file")],
)
def test_bad_record_names_are_clear_errors(tmp_path, capsys, flag, name, message):
    assert main(["fit", "default", "--out", str(tmp_path), flag, str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert message in err and name in err
    assert not (tmp_path / "fit.json").exists()  # refused before any work


def test_pressure_colour_scale():
    assert (
        nice_ceiling(0.37) == 0.5
        and nice_ceiling(0.5) == 0.5
        and nice_ceiling(1.2e-3) == 2e-3
        and nice_ceiling(7.0) == 10.0
    )
    c = pressure_colours(np.array([0.0, 1e-9, 0.25, 0.5, 1.0, 3.0]), 1.0)
    assert (c[0] == NO_CONTACT_COLOUR).all()
    assert np.array_equal(c[1], PRESSURE_RAMP[0].astype(np.uint8))
    assert np.array_equal(c[2], PRESSURE_RAMP[1]) and np.array_equal(c[3], PRESSURE_RAMP[2])
    assert np.array_equal(c[4], PRESSURE_RAMP[4]) and np.array_equal(c[5], PRESSURE_RAMP[4])  # clipped at the top


def test_rerun_viewer_address():
    from warpmask.records.rerun import viewer_url

    assert viewer_url("10.0.0.2:9877") == "rerun+http://10.0.0.2:9877/proxy"
    assert viewer_url("rerun+https://viewer.example/proxy") == "rerun+https://viewer.example/proxy"


def test_plots_without_matplotlib_is_a_clear_error_before_any_work(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else real(name, *a))
    assert main(["design", "default", "--out", str(tmp_path), "--plots", "--quiet"]) == 2
    assert 'pip install "warpmask[plots]"' in capsys.readouterr().err
    assert not (tmp_path / "design.json").exists()


def test_therapy_records_the_seal_margin_of_every_step(tmp_path):
    """With [therapy], each design step's seal margin along the trajectory [cmH2O] reaches the
    Rerun recording and the USD stage, and equals the seal check of the step's own pressure."""
    from warpmask.therapy.seal import seal_report
    from warpmask.therapy.settings import CMH2O_MPA

    scene = scene_file(tmp_path, therapy={"pressure": 12.0})
    out = tmp_path / "design"
    assert (
        main(
            [
                "design",
                str(scene),
                "--out",
                str(out),
                "--steps",
                "2",
                "--quiet",
                "--rerun",
                str(out / "d.rrd"),
                "--usd",
                str(out / "d.usda"),
            ]
        )
        == 0
    )
    data = json.loads((out / "design.json").read_text())
    chunks, _ = _read_rrd(out / "d.rrd")
    assert _steps(chunks["/profiles/seal_margin"]) == list(range(data["steps"] + 1))
    stage = Usd.Stage.Open(str(out / "d.usda"))
    margin = stage.GetAttributeAtPath("/World/Cushion/Deformed.warpmask:sealMargin")
    assert list(margin.GetTimeSamples()) == list(range(data["steps"] + 1))
    # The last step against the seal check of the written deformed shell and its pressure.
    ply = trimesh.load(out / "deformed.ply", process=False)
    pressure = np.asarray(ply.metadata["_ply_raw"]["vertex"]["data"]["pressure"])
    from design_scenes import coarse_setup

    grid = coarse_setup().model.topology.surface_grid
    expected = seal_report(grid, pressure, ply.vertices, 12.0 * CMH2O_MPA).margin / CMH2O_MPA
    assert np.allclose(np.asarray(margin.Get(data["steps"])), expected, rtol=1e-5, atol=1e-4)
    assert _validation_errors(stage) == []
    assert data["therapy"]["optimised"]["seal"]["air_pressure_cmH2O"] == pytest.approx(12.0)
    assert "## Seal under therapy" in (out / "report.md").read_text()
