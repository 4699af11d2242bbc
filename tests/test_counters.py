"""Counts of device work (warpmask.sim.counters): exact on a known sequence, and reported by a fit."""

import json

import numpy as np
import pytest
import warp as wp

from warpmask.cli import main
from warpmask.kernels import pcg as pcg_kernels
from warpmask.sim.counters import count_device_work


def test_counts_are_exact_on_a_known_sequence_and_nothing_is_left_patched():
    a = wp.zeros((1, 4), dtype=wp.vec3d, device="cpu")
    b = wp.zeros((1, 4), dtype=wp.vec3d, device="cpu")
    out = wp.zeros(1, dtype=wp.float64, device="cpu")
    launch = wp.launch
    with count_device_work() as work:
        for _ in range(3):
            wp.launch(pcg_kernels.dot_kernel, dim=(1, 4), inputs=[a, b], outputs=[out], device="cpu")
        out.zero_()
        wp.copy(a, b)
        out.numpy()
        out.numpy()
        with pytest.raises(RuntimeError, match="cannot nest"):
            with count_device_work():
                pass
    assert work.to_mapping() == {
        "kernel_launches": 3,
        "graph_launches": 0,
        "copies_and_fills": 2,
        "read_backs": 2,
        "allocations": 0,
    }
    assert work.per(2)["kernel_launches"] == 1.5
    assert wp.launch is launch  # restored
    out.numpy()
    assert work.read_backs == 2  # counting stopped with the block


def test_allocations_are_counted_once_each_and_views_are_not():
    a = wp.zeros((2, 3), dtype=wp.float64, device="cpu")
    init = wp.array.__init__
    with count_device_work() as work:
        wp.zeros(3, dtype=wp.float64, device="cpu")
        wp.empty(2, dtype=wp.float64, device="cpu")
        wp.clone(a)
        wp.zeros_like(a)
        wp.full(3, 1.5, dtype=wp.float64, device="cpu")
        wp.array(np.ones(3), dtype=wp.float64, device="cpu")
        view = a[1]  # a view of a's memory: no allocation
        assert view.shape == (3,)
    assert work.allocations == 6  # (zeros, clone and full also fill or copy: counted there too)
    assert wp.array.__init__ is init  # restored


def test_a_fit_reports_its_device_work(tmp_path):
    from design_scenes import scene_file

    out = tmp_path / "fit"
    assert main(["fit", str(scene_file(tmp_path)), "--out", str(out), "--quiet", "--device", "cpu"]) == 0
    fit = json.loads((out / "fit.json").read_text())
    work, solve = fit["device_work"], fit["solve"]
    # The Newton loop decides on the device: one graph holds its steps after the first (whose
    # launches load the kernels), and the counts and the report come back in one read, however
    # many steps it took (the host loop reads several times a step: tests/test_device_newton.py).
    assert solve["newton_control"] == "device-graph"
    assert work["graph_launches"] == 1
    assert work["read_backs"] == 1 < solve["newton_iterations"]
    assert work["kernel_launches"] > 5 * solve["newton_iterations"] > 0
    assert np.isfinite(list(work.values())).all()


def test_a_design_reports_its_device_work_per_step(tmp_path):
    from design_scenes import scene_file

    out = tmp_path / "design"
    code = main(["design", str(scene_file(tmp_path)), "--out", str(out), "--steps", "2", "--quiet", "--no-plots"])
    assert code == 0
    design = json.loads((out / "design.json").read_text())
    work = design["device_work"]
    assert work["total"]["kernel_launches"] == pytest.approx(work["per_step"]["kernel_launches"] * design["steps"])
    assert work["per_evaluation"]["read_backs"] * design["evaluations"] == pytest.approx(work["total"]["read_backs"])
    assert work["per_step"]["read_backs"] >= 1.0  # the optimiser reads each step's objective back
    # Its part profile (sim.profile): the parts and the rest add up to the whole design's time.
    profile = design["profile_s"]
    assert profile["optimisation/forward solve"] > 0 and profile["optimisation/gradient"] > 0
    assert sum(v for k, v in profile.items() if k != "total") == pytest.approx(profile["total"])
    assert profile["total"] == pytest.approx(design["table1"]["time_s"], rel=0.05)
