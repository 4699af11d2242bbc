"""Batch design: a batch equals its faces run one by one, failures stay with their face, an
interrupted batch resumes, sampling from a face model is deterministic."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from design_scenes import COARSE

from warpmask.cli import main
from warpmask.commands.design import run_design, run_design_batch
from warpmask.commands.design_slots import DesignSlots
from warpmask.commands.placement import SceneSetup, place_scene, setup_scene
from warpmask.design.map import Coupling, DesignMap
from warpmask.design.optimizer import OptimiserSettings
from warpmask.design.settings import DesignSettings
from warpmask.face.headform import HeadformSize, make_headform
from warpmask.io.scene import scene_from_mapping
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import SolverSettings

SIZES = ("small", "large")


def _scene(size: str):
    return scene_from_mapping(
        {
            "scene": {"name": size},
            "face": {"headform": size},
            "cushion": {"template": "full-face"},
            "discretisation": dict(COARSE),
        }
    )


def _batch(scenes):
    placed = [place_scene(s) for s in scenes]
    builder = ModelBuilder()
    for p in placed:
        builder.add_cushion(p.design, builder.add_face(p.face))
    model = builder.finalize(resolution=scenes[0].resolution, material=scenes[0].material)
    return model, [
        SceneSetup(scene=p.scene, face=p.face, landmarks=p.landmarks, design=p.design, model=model, faces=[p.face])
        for p in placed
    ]


def test_an_invalid_design_in_a_batch_leaves_the_others_alone():
    model, _ = _batch([_scene(s) for s in SIZES])
    design_map = DesignMap(model, solver_settings=SolverSettings(tolerance=1e-8), coupling=Coupling.INDEPENDENT)
    z = np.zeros((2, design_map.variable_count))
    z[0, 4::7] = -50.0  # design 0: every flap length negative, an invalid shell
    z[1, 0] = 0.3
    both = design_map.evaluate(z, True)
    assert (
        list(both.design_valid) == [False, True] and "inverted" in both.design_reason[0] and both.design_reason[1] == ""
    )
    assert not both.valid and np.isinf(both.per_design[0])
    ok = np.zeros_like(z)
    ok[1, 0] = 0.3
    reference = design_map.evaluate(ok, True)
    assert both.per_design[1] == pytest.approx(reference.per_design[1], rel=1e-7)
    assert (
        np.abs(both.design_gradient[1] - reference.design_gradient[1]).max()
        <= 1e-6 * np.abs(reference.design_gradient[1]).max()
    )


def test_a_from_rest_check_of_some_designs_of_a_batch_solves_only_those_from_rest():
    """The checked design lands where a check of the whole batch puts it; the other one starts at
    its own equilibrium and stays there (no Newton step from rest for a design not checked)."""
    model, _ = _batch([_scene(s) for s in SIZES])
    design_map = DesignMap(model, solver_settings=SolverSettings(tolerance=1e-8), coupling=Coupling.INDEPENDENT)
    z = 0.2 * np.random.default_rng(1).normal(size=(2, design_map.variable_count))
    warm = design_map.evaluate(z, True)
    evaluate = design_map.evaluate

    def from_rest(mask):  # the check's own solve: the first evaluation it makes
        seen = []
        design_map.evaluate = lambda *a, **k: seen.append(evaluate(*a, **k)) or seen[-1]
        try:
            design_map.check_from_rest(warm, mask)
        finally:
            del design_map.evaluate
        return seen[0]

    some, every = from_rest(np.array([True, False])), from_rest(None)
    assert some.per_design[0] == pytest.approx(every.per_design[0], rel=1e-9)  # design 0 from rest, both times
    np.testing.assert_allclose(some.positions.numpy()[0], every.positions.numpy()[0], rtol=0, atol=1e-9)
    # Design 1 started at its equilibrium and stayed there.
    np.testing.assert_allclose(some.positions.numpy()[1], warm.positions.numpy()[1], rtol=0, atol=1e-9)
    assert some.per_design[1] == pytest.approx(warm.per_design[1], rel=1e-12)


def _faces(tmp_path, n_good=2):
    folder = tmp_path / "faces"
    folder.mkdir()
    for size in ("small", "medium", "large")[:n_good]:
        face = make_headform(HeadformSize[size.upper()])
        trimesh.Trimesh(face.vertices, face.triangles, process=False).export(folder / f"{size}.ply")
    return folder


def _coarse_tables(tmp_path, placement: str = "enabled = false"):
    """Tables of a coarse batch; its placement search off unless ``placement`` (the table's
    lines) says otherwise: on by default, it would add about 20 s a face to tests not about it."""
    path = tmp_path / "coarse.toml"
    lines = "[discretisation]\n" + "".join(f"{k} = {v}\n" for k, v in COARSE.items())
    path.write_text(lines + f"[placement]\n{placement}\n")
    return path


def _results(out):
    return {p.parent.name: json.loads(p.read_text()) for p in (out / "faces").glob("*/result.json")}


def test_batch_cli_isolates_a_corrupt_face_and_writes_the_summary(tmp_path, capsys):
    folder = _faces(tmp_path)
    (folder / "corrupt.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    face = make_headform(HeadformSize.MEDIUM)
    bad = face.vertices.copy()
    bad[10] = np.nan
    trimesh.Trimesh(bad, face.triangles, process=False).export(folder / "nan.ply")
    out = tmp_path / "out"
    argv = [
        "batch",
        str(folder),
        "--out",
        str(out),
        "--scene",
        str(_coarse_tables(tmp_path)),
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--format",
        "none",
    ]
    assert main(argv) == 3  # some faces failed
    err = capsys.readouterr().err
    assert "corrupt failed at setup" in err and "nan failed at setup" in err
    results = _results(out)
    assert set(results) == {"small", "medium", "corrupt", "nan"}
    assert results["corrupt"]["status"] == "failed" and "corrupt.ply" in results["corrupt"]["error"]
    assert results["nan"]["status"] == "failed" and "NaN" in results["nan"]["error"]
    for name in ("small", "medium"):
        r = results[name]
        assert r["status"] == "done" and r["valid"] and r["steps"] == 2 and r["batch"]["size"] == 4
        assert r["batch"]["maps"] == 1  # designed together, in one map of the two faces that could be set up
        assert r["optimised_E_leak"] < r["initial_E_leak"]
        assert (out / "faces" / name / "design.json").exists() and not (
            out / "faces" / name / "cushion_shell.stl"
        ).exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"] == {"faces": 4, "done": 2, "failed": 2, "pending": 0}
    csv_rows = (out / "summary.csv").read_text().strip().splitlines()
    assert len(csv_rows) == 5 and csv_rows[0].startswith("face,status,valid")
    assert "| small | done |" in (out / "summary.md").read_text()


def test_batch_places_each_face_before_designing_the_shapes_together(tmp_path):
    """Each face's size and placement is chosen on its own, then the shapes are designed in one
    batch from there: a face's initial E_leak is its placement's end, and result.json says which
    size was chosen."""
    folder = _faces(tmp_path)
    out = tmp_path / "out"
    tables = _coarse_tables(tmp_path, placement='sizes = ["medium", "large"]\nsteps = 2')
    argv = ["batch", str(folder), "--out", str(out), "--scene", str(tables), "--steps", "1", "--batch-size", "2"]
    assert main([*argv, "--format", "none", "--quiet"]) == 0
    for name, r in _results(out).items():
        assert r["status"] == "done" and r["batch"]["size"] == 2, r
        p = r["placement"]
        assert [c["size"] for c in p["candidates"]] == ["medium", "large"]
        chosen = next(c for c in p["candidates"] if c["size"] == p["size"])
        assert chosen["end"]["objective"] <= chosen["start"]["objective"]
        assert r["initial_E_leak"] == pytest.approx(chosen["end"]["E_leak"], rel=1e-4), name
        assert json.loads((out / "faces" / name / "design.json").read_text())["placement"]["size"] == p["size"]


def test_an_interrupted_batch_resumes_without_redoing_finished_faces(tmp_path):
    folder = _faces(tmp_path, n_good=3)
    out = tmp_path / "out"
    argv = [
        sys.executable,
        "-m",
        "warpmask.cli",
        "batch",
        str(folder),
        "--out",
        str(out),
        "--scene",
        str(_coarse_tables(tmp_path)),
        "--steps",
        "2",
        "--batch-size",
        "1",
        "--format",
        "none",
        "--quiet",
    ]
    env = dict(os.environ)
    process = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while not list((out / "faces").glob("*/result.json")) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.2)
    process.kill()
    process.wait()
    first = _results(out)
    assert 1 <= len(first) < 3, "the batch was killed after its first face and before its last"
    stamps = {name: (out / "faces" / name / "result.json").stat().st_mtime_ns for name in first}
    assert subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True).returncode == 0
    final = _results(out)
    assert set(final) == {"small", "medium", "large"} and all(r["status"] == "done" for r in final.values())
    for name, stamp in stamps.items():  # finished faces were skipped, not redone
        assert (out / "faces" / name / "result.json").stat().st_mtime_ns == stamp
        assert final[name] == first[name]
    assert json.loads((out / "summary.json").read_text())["totals"]["done"] == 3


def _toy_model(tmp_path):
    """A linear face model in the ICT layout: the medium headform and three smooth modes."""
    from warpmask.face.landmarks import detect_landmarks

    face = make_headform(HeadformSize.MEDIUM)
    v = face.vertices
    marks = detect_landmarks(face).to_mapping()
    nearest = {k: int(np.argmin(np.linalg.norm(v - np.asarray(p), axis=1))) for k, p in marks.items()}
    l68 = np.zeros(68, dtype=np.int32)
    l68[33], l68[48], l68[54] = nearest["subnasale"], nearest["mouth_right"], nearest["mouth_left"]
    scale = np.stack([v * [0.03, 0.0, 0.0], v * [0.0, 0.03, 0.0], np.tile([0.0, 0.0, 1.0], (len(v), 1))]).astype(
        np.float16
    )
    path = tmp_path / "toy_model.npz"
    np.savez(
        path,
        mean=v.astype(np.float32),
        identity_basis=scale,
        triangles=face.triangles,
        landmark68_vertices=l68,
        nose_tip_vertex=nearest["nose_tip"],
        sellion_vertex=nearest["sellion"],
    )
    return path


def test_sampling_is_deterministic_for_a_seed(tmp_path):
    from warpmask.commands.batch import sampled_faces

    model = _toy_model(tmp_path)
    a = sampled_faces(model, 3, seed=7, out=tmp_path / "a")
    b = sampled_faces(model, 4, seed=7, out=tmp_path / "b")
    c = sampled_faces(model, 3, seed=8, out=tmp_path / "c")
    load = lambda job: trimesh.load(job.path, process=False).vertices  # noqa: E731
    for x, y in zip(a, b):  # the same seed: the same faces, and more samples keep the first ones
        assert np.array_equal(load(x), load(y)) and x.landmarks == y.landmarks
    assert not np.allclose(load(a[0]), load(c[0]))
    assert not np.allclose(load(a[0]), load(a[1]))
    assert np.allclose(a[0].landmarks["nose_tip"], 0.0)  # moved to the nose tip


def test_evaluate_mode_matches_a_single_fit(tmp_path):
    model = _toy_model(tmp_path)
    out = tmp_path / "study"
    tables = _coarse_tables(tmp_path)
    tables.write_text(
        tables.read_text() + "[solver]\ntolerance = 1e-10\n"
    )  # both equilibria tight: the measures agree closely
    assert (
        main(
            [
                "batch",
                "--sample",
                "2",
                "--model",
                str(model),
                "--seed",
                "3",
                "--sigma",
                "0.5",
                "--out",
                str(out),
                "--scene",
                str(tables),
                "--evaluate",
                "--quiet",
            ]
        )
        == 0
    )
    results = _results(out)
    assert len(results) == 2 and all(r["status"] == "done" and r["mode"] == "evaluate" for r in results.values())
    name, record = sorted(results.items())[0]
    scene = tmp_path / "one.toml"
    evaluated = json.loads((out / "faces" / name / "fit.json").read_text())
    assert evaluated["tets"] == 320 and evaluated["solve"]["status"] == "converged"
    from warpmask.commands.batch import sampled_faces

    job = {j.name: j for j in sampled_faces(model, 2, seed=3, sigma=0.5, out=out)}[
        name
    ]  # the same draw: the same landmarks
    landmarks = "".join(f"{k} = {v}\n" for k, v in job.landmarks.items())
    scene.write_text(
        f'[face]\npath = "{out / "faces" / name / "face.ply"}"\n[landmarks]\n{landmarks}[cushion]\ntemplate = '
        '"full-face"\n' + tables.read_text()
    )
    assert main(["fit", str(scene), "--out", str(tmp_path / "fit")]) == 0
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert record["initial_E_leak"] == pytest.approx(fit["measures"]["E_leak"], rel=1e-6)
    assert record["initial_E_comf"] == pytest.approx(fit["measures"]["E_comf"], rel=1e-6)


def test_ict_model_samples_design_in_a_batch(tmp_path, faces_dir):
    out = tmp_path / "ict"
    argv = [
        "batch",
        "--sample",
        "2",
        "--model",
        str(faces_dir / "ict_facekit_face_model.npz"),
        "--out",
        str(out),
        "--scene",
        str(_coarse_tables(tmp_path)),
        "--steps",
        "1",
        "--format",
        "none",
        "--quiet",
    ]
    assert main(argv) == 0
    results = _results(out)
    assert len(results) == 2 and all(
        r["status"] == "done" and r["optimised_E_leak"] < r["initial_E_leak"] for r in results.values()
    )


def test_a_cushion_that_cannot_be_meshed_fails_alone(tmp_path, monkeypatch):
    import warpmask.commands.batch as batch
    from warpmask.geometry.cushion import ProfileParam

    folder = _faces(tmp_path)
    place = batch.place_scene

    def place_with_a_folding_shell(scene, **kw):
        placed = place(scene, **kw)
        if scene.name == "small":  # a flap ten times too wide: profile planes cross whatever the frames
            kp = placed.design.key_profiles.copy()
            kp[:, [ProfileParam.FLAP_LENGTH, ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]] *= 10.0
            placed.design = placed.design.copy(key_profiles=kp)
        return placed

    monkeypatch.setattr(batch, "place_scene", place_with_a_folding_shell)
    tables = {"discretisation": dict(COARSE)}
    rows = batch.run_batch(
        batch.face_jobs([folder]),
        tmp_path / "out",
        batch.BatchSettings(batch_size=2, evaluate_only=True, tables=tables),
    )
    by_face = {r["face"]: r for r in rows}
    assert (
        by_face["small"]["status"] == "failed"
        and by_face["small"]["stage"] == "mesh"
        and "cross" in by_face["small"]["error"]
    )
    assert by_face["medium"]["status"] == "done"
    assert json.loads((tmp_path / "out" / "faces" / "medium" / "result.json").read_text())["batch"]["size"] == 1


def test_a_batch_and_slots_that_faces_join_and_leave_design_each_face_as_it_would_alone():
    """A batch of the small and large faces (one map); and two slots for three faces: the large
    face starts alone, the medium one joins it two batch evaluations later, and when the large
    one stops the small one takes its slot (each join builds a new map that carries the designs
    going on).  Every design equals its run alone."""
    settings = DesignSettings(optimiser=OptimiserSettings(max_steps=2))
    scenes = {s: _scene(s) for s in ("large", "medium", "small")}
    placed = {s: place_scene(scene) for s, scene in scenes.items()}

    def setup(size):
        p = placed[size]
        return SceneSetup(
            scene=p.scene, face=p.face, landmarks=p.landmarks, design=p.design, model=None, faces=[p.face]
        )

    def model_of(setups):
        builder = ModelBuilder()
        for s in setups:
            builder.add_cushion(s.design, builder.add_face(s.face))
        return builder.finalize(resolution=setups[0].scene.resolution, material=setups[0].scene.material)

    batch = [setup("small"), setup("large")]
    designed = {
        "batch " + s: r
        for s, r in zip(("small", "large"), run_design_batch(model_of(batch), batch, settings, SolverSettings()))
    }

    slots = DesignSlots(2, settings, SolverSettings())
    spent = []  # the wall time of every admit and run [s]
    for name in ("admit", "run"):
        method = getattr(slots, name)

        def timed(*args, _method=method, **kwargs):
            start = time.perf_counter()
            try:
                return _method(*args, **kwargs)
            finally:
                spent.append(time.perf_counter() - start)

        setattr(slots, name, timed)

    def join(size):
        new = setup(size)
        slots.admit(model_of(slots.setups + [new]), [new], [size])

    join("large")
    assert slots.run(rounds=2) == [] and slots.free == 1
    first = slots.map
    join("medium")
    # The large design carries its normalisation, accepted variables and equilibrium into the new
    # map: evaluated there at its accepted point (the medium one at its start), the batch solve is
    # converged from its first iterate, no Newton step for either.
    large, medium = slots.rows
    assert slots.map.reference[0] == first.reference[0]
    np.testing.assert_array_equal(slots.map.accepted[0], large.problem.z)
    assert slots.map.evaluate(np.stack([large.problem.z, medium.problem.z]), True).report.newton_iterations == 0
    finished = slots.run(refill=1)
    assert [tag for tag, _ in finished] == ["large"] and slots.free == 1  # it started first
    join("small")
    finished += slots.run()
    assert slots.maps == 3 and slots.carried == 2 and slots.free == 2
    assert [tag for tag, _ in finished] == ["large", "medium", "small"]
    # The faces' times share out the slots' wall time: every round among the designs in it.
    assert sum(r.seconds for _, r in finished) == pytest.approx(sum(spent), rel=0.004)
    designed.update(finished)
    alone = {s: run_design(setup_scene(scene), settings, SolverSettings()) for s, scene in scenes.items()}
    for name, together in designed.items():
        a_run = alone[name.split()[-1]]
        assert len(together.optimiser.history) == len(a_run.optimiser.history)
        # The equilibria agree to the solve's tolerance (1e-8), so every step and measure does.
        for a, b in zip(a_run.optimiser.history, together.optimiser.history):
            assert b.objective == pytest.approx(a.objective, rel=1e-6)
            assert b.step_size == a.step_size
        assert np.abs(together.optimiser.z - a_run.optimiser.z).max() < 1e-5
        for key in ("E_leak", "E_comf"):
            assert together.final.terms[0][key] == pytest.approx(a_run.final.terms[0][key], rel=1e-6)


def test_faces_set_up_in_a_process_ahead_of_the_slots_design_as_those_set_up_in_turn(tmp_path):
    """The set-up process (the default) hands over the same faces as a set-up in turn (0): the
    designs are bit for bit the same, and a face that fails there is recorded with its stage."""
    folder = _faces(tmp_path, n_good=1)
    (folder / "corrupt.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    runs = {}
    for workers in ("0", "1"):
        out = tmp_path / f"out{workers}"
        argv = ["batch", str(folder), "--out", str(out), "--scene", str(_coarse_tables(tmp_path)), "--steps", "1"]
        assert main([*argv, "--batch-size", "2", "--setup-workers", workers, "--format", "none", "--quiet"]) == 3
        runs[workers] = _results(out)
    a, b = runs["0"]["small"], runs["1"]["small"]
    assert a["status"] == b["status"] == "done"
    assert (a["optimised_E_leak"], a["optimised_E_comf"]) == (b["optimised_E_leak"], b["optimised_E_comf"])
    assert runs["1"]["corrupt"]["status"] == "failed" and runs["1"]["corrupt"]["stage"] == "setup"
    assert runs["1"]["corrupt"]["error"] == runs["0"]["corrupt"]["error"]


def test_a_writer_thread_writes_each_face_and_a_failed_write_stays_with_its_face(tmp_path, monkeypatch):
    """The files of a finished design are written off the design loop, by the writer thread, and
    each ``result.json`` is there when the batch returns; a face whose writing fails is recorded
    at the writing stage and the others are done."""
    from warpmask.commands import design

    written, write = {}, design.DesignOutputs.write

    def spy(self, out, **kw):
        written[Path(out).name] = threading.current_thread().name
        if Path(out).name == "small":
            raise OSError("disk full")
        return write(self, out, **kw)

    monkeypatch.setattr(design.DesignOutputs, "write", spy)
    folder, out = _faces(tmp_path), tmp_path / "out"
    argv = ["batch", str(folder), "--out", str(out), "--scene", str(_coarse_tables(tmp_path)), "--steps", "1"]
    assert main([*argv, "--batch-size", "2", "--setup-workers", "0", "--format", "none", "--quiet"]) == 3
    assert set(written) == {"small", "medium"} and all(n.startswith("warpmask-writer") for n in written.values())
    results = _results(out)
    assert results["small"]["status"] == "failed" and results["small"]["stage"] == "writing"
    assert "disk full" in results["small"]["error"]
    assert results["medium"]["status"] == "done" and (out / "faces" / "medium" / "report.md").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"] == {"faces": 2, "done": 1, "failed": 1, "pending": 0}


def test_faces_whose_batch_map_cannot_be_built_are_designed_one_at_a_time(tmp_path, monkeypatch, capsys):
    """A failure building the new batch map that names no face (here injected) does not stop the
    batch: its new faces are designed alone, each with its own result."""
    admit = DesignSlots.admit

    def failing(self, model, setups, tags=None):
        if len(setups) > 1:
            raise RuntimeError("out of device memory")
        return admit(self, model, setups, tags)

    monkeypatch.setattr(DesignSlots, "admit", failing)
    folder, out = _faces(tmp_path), tmp_path / "out"
    argv = ["batch", str(folder), "--out", str(out), "--scene", str(_coarse_tables(tmp_path)), "--steps", "1"]
    assert main([*argv, "--batch-size", "2", "--setup-workers", "0", "--format", "none", "--quiet"]) == 0
    assert "a batch of 2 faces failed (RuntimeError: out of device memory); running them one at a time" in (
        capsys.readouterr().err
    )
    results = _results(out)
    assert {r["status"] for r in results.values()} == {"done"} and {r["batch"]["size"] for r in results.values()} == {1}
