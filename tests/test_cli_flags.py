"""Every flag is checked before any work: a bad value is exit 2 and one line on stderr naming the
flag; Ctrl-C ends a design on its last accepted step, written and marked; a Rerun recording being
written is a visible file with a note beside it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import warp as wp

from warpmask.cli import main
from warpmask.commands import actions
from warpmask.design.optimizer import OptimiserSettings, StopReason, minimise

BAD = [
    (["design", "default", "--steps", "-1"], "--steps", "integer >= 1"),
    (["design", "default", "--steps", "0"], "--steps", "integer >= 1"),
    (["design", "default", "--gradient", "forward"], "--gradient", "invalid choice"),
    (["batch", "face.ply", "--steps", "-1"], "--steps", "integer >= 1"),
    (["batch", "face.ply", "--batch-size", "0"], "--batch-size", "integer >= 1"),
    (["batch", "face.ply", "--sample", "-2"], "--sample", "integer >= 0"),
    (["fit", "default", "--tolerance", "-1"], "--tolerance", "between 0 and 1"),
    (["fit", "default", "--tolerance", "nan"], "--tolerance", "not a finite number"),
    (["fit", "default", "--contact-weight", "0"], "--contact-weight", "positive"),
    (["fit", "default", "--pressure", "200"], "--pressure", "[0, 100] cmH2O"),
    (["fit", "default", "--strap-force", "-3"], "--strap-force", "positive"),
    (["fit", "default", "--tissue", "0.05", "-5"], "--tissue", "positive"),
    (["compare", "default", "--steps", "x"], "--steps", "not an integer"),
    (["mould", "designdir", "--wall", "-1"], "--wall", "positive"),
    (["mould", "designdir", "--profile-samples", "0"], "--profile-samples", "integer >= 1"),
    (["fit", "default", "--device", "gpu"], "--device gpu", "not a Warp device"),
    (["design", "default", "--hold-force", "-1"], "--hold-force", "number >= 0"),
    (["kernels", "--arch", "hopper"], "--arch", "not a GPU architecture such as sm_90"),
    (["kernels", "--arch", "sm_9"], "--arch", "not a GPU architecture such as sm_90"),
]


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize(("argv", "flag", "message"), BAD, ids=[" ".join(a[:1] + a[2:]) for a, _, _ in BAD])
def test_a_bad_flag_is_one_line_and_exit_2_before_any_work(tmp_path, capsys, argv, flag, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        exit_code = main([*argv, "--out", str(out)])
        raise SystemExit(exit_code)
    assert info.value.code == 2
    line = _one_line(capsys.readouterr().err)
    assert flag in line and message in line, line
    assert not (out / "fit.json").exists() and not (out / "design.json").exists()


def test_a_missing_cuda_device_is_one_line_naming_the_fix(tmp_path, capsys):
    count = wp.get_cuda_device_count()
    device = f"cuda:{count}"  # one past the last device there is (cuda:0 on a CPU-only machine)
    assert main(["fit", "default", "--out", str(tmp_path), "--device", device]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"--device {device}" in line
    assert ("use --device cpu" in line) if count == 0 else (f"cuda:{count - 1}" in line)


def test_an_out_that_is_a_file_or_cannot_be_written_is_refused_before_any_work(tmp_path, capsys):
    a_file = tmp_path / "results.txt"
    a_file.write_text("not a folder")
    assert main(["design", "default", "--out", str(a_file)]) == 2
    assert "is a file, not a folder" in _one_line(capsys.readouterr().err)
    # A folder under a file cannot be made (as root too, where permissions would not stop it).
    assert main(["fit", "default", "--out", str(a_file / "sub")]) == 2
    assert "cannot write there" in _one_line(capsys.readouterr().err)


def test_a_tissue_layer_that_is_not_soft_is_one_line(tmp_path, capsys):
    assert main(["fit", "default", "--out", str(tmp_path), "--tissue", "50", "5", "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--tissue 50 5" in line and "MPa" in line


def test_a_held_force_on_unnormalised_measures_is_one_line(tmp_path, capsys):
    scene = tmp_path / "paper_weights.toml"
    scene.write_text('[face]\nheadform = "medium"\n[design]\nnormalise = false\n')
    assert main(["design", str(scene), "--out", str(tmp_path / "d"), "--hold-force", "5", "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--hold-force 5" in line and "normalise" in line and str(scene) in line
    assert not (tmp_path / "d" / "design.json").exists()


def test_ctrl_c_keeps_the_last_accepted_step():
    target = np.array([1.0, -2.0, 0.5])
    calls = []

    def evaluate(z, gradient):
        calls.append(z.copy())
        if len(calls) == 4:
            raise KeyboardInterrupt
        d = z - target
        return _Eval(float(d @ d), True, 2.0 * d)

    result = minimise(evaluate, np.zeros(3), OptimiserSettings(max_steps=10))
    assert result.stop is StopReason.INTERRUPTED
    assert len(calls) == 4 and result.history[-1].step >= 1
    # The result is the last accepted point, not the interrupted trial.
    assert np.array_equal(result.z, calls[result.history[-1].evaluations - 1])
    assert result.best.objective == result.history[-1].objective


def test_ctrl_c_in_the_cli_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(actions, "fit", interrupted)
    assert main(["fit", "default", "--out", str(tmp_path), "--quiet"]) == 130
    assert "interrupted" in _one_line(capsys.readouterr().err)


def test_a_rerun_recording_being_written_is_visible_with_a_note(tmp_path):
    from warpmask.records.rerun import RerunRecorder

    path = tmp_path / "design.rrd"
    recorder = RerunRecorder("warpmask test", path=path)
    partial, note = tmp_path / "design.partial.rrd", tmp_path / "design.partial.txt"
    assert "design.partial.rrd" in note.read_text() and "killed" in note.read_text()
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
    files = recorder.close()
    assert files == {"rerun": str(path)}
    assert path.is_file() and not partial.exists() and not note.exists()


class _Eval:
    def __init__(self, objective, valid, gradient):
        self.objective, self.valid, self.gradient, self.reason = objective, valid, gradient, ""


def test_design_summary_says_interrupted(tmp_path, monkeypatch, capsys):
    """The design command writes the interrupted run's last accepted design and exits 130."""
    import warpmask.design.optimizer as optimizer

    real = optimizer.minimise

    def interrupt_after_one_step(evaluate, z0, settings, **kw):
        calls = [0]

        def counting(z, gradient):
            calls[0] += 1
            if calls[0] == 3:
                raise KeyboardInterrupt
            return evaluate(z, gradient)

        return real(counting, z0, settings, **kw)

    monkeypatch.setattr("warpmask.commands.design.minimise", interrupt_after_one_step)
    out = tmp_path / "d"
    scene = tmp_path / "coarse.toml"
    scene.write_text('[face]\nheadform = "medium"\n[discretisation]\nn_u = 5\nn_t = 24\n')
    assert main(["design", str(scene), "--out", str(out), "--quiet", "--steps", "5", "--no-place"]) == 130
    assert "interrupted" in capsys.readouterr().err
    summary = json.loads((out / "design.json").read_text())
    assert summary["stop"] == StopReason.INTERRUPTED.value and summary["steps"] >= 1
