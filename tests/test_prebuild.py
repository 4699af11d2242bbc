"""Building the kernels ahead of their first use (``warpmask kernels``, :mod:`warpmask.prebuild`):
every kernel module is listed, what no tape records builds no backward kernel, and a module built
ahead is the one a later launch finds in the cache (it builds nothing more)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from warpmask import prebuild

KERNELS = Path(__file__).resolve().parent.parent / "kernels"


def test_every_kernel_module_is_listed_then_the_band_tiles():
    entries = prebuild.kernel_modules()
    labels = [e.label for e in entries]
    with_kernels = sorted(p.stem for p in KERNELS.glob("*.py") if "@wp.kernel" in p.read_text())
    assert labels[: len(with_kernels)] == with_kernels
    band = ["band stiffness on a tape", "band serial tiles (B = 60)", "band reduction tiles (B = 60)"]
    assert labels[len(with_kernels) :] == band
    assert all(e.kernel_count >= 1 for e in entries)
    # For one device only the band tiles its BandMethod.AUTO runs.
    assert [e.label for e in prebuild.kernel_modules(gpu=True)][-1] == "band reduction tiles (B = 60)"
    assert [e.label for e in prebuild.kernel_modules(gpu=False)][-2:] == ["band stiffness on a tape", band[1]]


def test_only_what_a_tape_records_builds_a_backward():
    entries = {e.label: e for e in prebuild.kernel_modules(12)}
    # Never on a tape: the band's tile kernels (TapedBand records their adjoint itself), the Newton
    # loop's control and the line search's choice of step.
    for label in ("band serial tiles (B = 12)", "band reduction tiles (B = 12)", "newton_control", "line_search"):
        assert entries[label].backward_count == 0, label
    # On the tape of a fixed-iteration solve and of the design's map: the elastic forces, the
    # contact penalty, the band's assembly and the sweep keep their backward kernels.
    taped = (("elastic", 4), ("sweep", 4), ("contact", 2), ("band_solve", 3), ("band stiffness on a tape", 1))
    for label, least in taped:
        assert entries[label].backward_count >= least, label
    assert entries["contact"].backward_count < entries["contact"].kernel_count  # its set-up kernels have none
    assert entries["band_solve"].backward_count < entries["band_solve"].kernel_count  # K for Newton has none


PROBE = """
import os, sys
from pathlib import Path
import warp as wp
wp.config.kernel_cache_dir = sys.argv[1]
wp.config.quiet = True
wp.init()
from warpmask import prebuild
from warpmask.kernels import pressure
(entry,) = [e for e in prebuild.kernel_modules() if e.label == "pressure"]
if sys.argv[2] == "build":
    print(f"{prebuild.build(entry, device='cpu'):.3f}")
elif sys.argv[2] == "gpu":
    try:
        prebuild.build(entry, arch=90)
        prebuild.build(entry, arch=90, ptx=True)
    except RuntimeError as exc:
        print("no NVRTC:", exc)
    else:
        print(" ".join(sorted(p.name for p in Path(sys.argv[1]).rglob("*.sm90*"))))
else:
    files = {p: p.stat().st_mtime_ns for p in Path(sys.argv[1]).rglob("*") if p.is_file()}
    wp.load_module(pressure, device="cpu")
    after = {p: p.stat().st_mtime_ns for p in Path(sys.argv[1]).rglob("*") if p.is_file()}
    print(sorted(str(p) for p in after if files.get(p) != after[p]))
"""


def _probe(cache: Path, what: str) -> str:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(KERNELS.parent), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(PROBE), str(cache), what], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().splitlines()[-1]


def test_a_module_built_ahead_is_found_by_its_first_launch(tmp_path):
    assert float(_probe(tmp_path, "build")) > 0.0
    built = sorted(p.name for p in tmp_path.rglob("*.o"))
    assert built and all(name.startswith("wp_warpmask.kernels.pressure") for name in built)
    assert _probe(tmp_path, "load") == "[]"  # the load wrote nothing: it found the build


def test_a_gpu_build_needs_no_gpu(tmp_path):
    listing = _probe(tmp_path, "gpu")
    if listing.startswith("no NVRTC"):
        pytest.skip(f"this Warp cannot build for sm_90 here: {listing}")
    names = listing.split()
    assert any(n.startswith("wp_warpmask.kernels.pressure") and n.endswith(".cubin") and "sm90" in n for n in names)
    assert any(n.endswith(".ptx") and "sm90" in n for n in names)


def test_build_names_one_target():
    (entry,) = [e for e in prebuild.kernel_modules() if e.label == "pressure"]
    with pytest.raises(ValueError, match="one of the two"):
        prebuild.build(entry)
    with pytest.raises(ValueError, match="one of the two"):
        prebuild.build(entry, device="cpu", arch=90)


def test_the_first_run_note_is_per_device(tmp_path, monkeypatch):
    import warp as wp

    from warpmask.cli import _first_compile

    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path))
    assert _first_compile("cpu") and _first_compile("cuda:0")
    built = tmp_path / "wp_warpmask.kernels.elastic_0123abc"
    built.mkdir()
    (built / "wp_warpmask.kernels.elastic_0123abc.cpu0eee9287.o").write_bytes(b"")
    assert not _first_compile("cpu") and _first_compile("cuda:0")  # built for the CPU only
    (built / "wp_warpmask.kernels.elastic_0123abc.sm90.cubin").write_bytes(b"")
    assert not _first_compile("cuda:0")


def test_the_command_builds_each_module_and_says_where(monkeypatch, capsys):
    from warpmask.cli import main

    (entry,) = [e for e in prebuild.kernel_modules() if e.label == "pressure"]
    monkeypatch.setattr(prebuild, "kernel_modules", lambda band_unknowns=None, gpu=None: [entry])
    assert main(["kernels", "--device", "cpu"]) == 0
    out, err = capsys.readouterr()
    assert "cpu: pressure: 2 kernels in" in err
    assert out.startswith("cpu: warpmask's kernels built in") and "into" in out
