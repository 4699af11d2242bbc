"""What every study shares: the run header of its results, atomic writes, docs/benchmarks.md, the face lists
and the baseline cushions a design is set beside.

A run header records the command (as it can be rerun, with the data folder as ``${WARPMASK_DATA}``), the date
(UTC), the commit and whether the library's files differed from it, the device (the Warp device string and its
CPU model or GPU card) and the machine (CPU, Python, Warp version).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
BENCH = REPO_ROOT / "docs" / "bench"
SHIPPED = ("default", "face1_paper_generic", "face1_paper_initial")  # the shipped scenes the sweeps start with
PAPER_SURFACE = ("maskdesign", "output", "custom_cushion_surface.obj")  # the paper's face1 design, under WARPMASK_DATA


# -- machine and code ---------------------------------------------------------------------------
def machine_info() -> dict:
    """CPU model and core counts (from /proc/cpuinfo and the OS), Python and Warp versions."""
    model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    try:
        import warp as wp

        warp_version = wp.config.version
    except Exception as exc:  # pragma: no cover - warp is a dependency
        warp_version = f"unavailable ({exc})"
    return {
        "cpu_model": model or platform.processor() or platform.machine(),
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "warp": warp_version,
    }


def device_name(device: str) -> str:
    """The GPU's name, or the CPU's model and usable cores, for a Warp device string."""
    import warp as wp

    d = wp.get_device(device)
    if d.is_cuda:
        return d.name
    machine = machine_info()
    return f"CPU ({machine['cpu_model']}, {machine['usable_cpus']} usable CPUs)"


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, check=True).stdout


# A copy of the tree on another machine names its commit here: an exported copy has no .git, and
# a copied checkout may carry a .git older than its files, so where it is set it wins.
COMMIT_VARIABLE = "WARPMASK_COMMIT"


def commit() -> str | None:
    """The code's commit as a short hash: $WARPMASK_COMMIT where set, else the checkout's HEAD
    (None outside a git checkout)."""
    named = os.environ.get(COMMIT_VARIABLE)
    if named:
        return named
    try:
        return _git("rev-parse", "--short", "HEAD").strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def provenance() -> str:
    """The code's commit and whether the library's files differ from it (others edit concurrently);
    where $WARPMASK_COMMIT names another commit than the checkout's git, both are said."""
    named = os.environ.get(COMMIT_VARIABLE)
    try:
        head = _git("rev-parse", "--short", "HEAD").strip()
        changed = _git("status", "--porcelain", "--", "warpmask", "kernels", "scenes").split("\n")
    except (OSError, subprocess.CalledProcessError):
        return f"commit {named} (an exported copy of the tree)" if named else "not a git checkout"
    dirty = [line[3:] for line in changed if line.strip()]
    state = f" with uncommitted changes to {', '.join(dirty)}" if dirty else " (library files clean)"
    if named and (named != head or dirty):
        return f"commit {named} (named by {COMMIT_VARIABLE}; the copy's own git says commit {head}{state})"
    return f"commit {head}{state}"


def public_path(text: str) -> str:
    """A path or command as the results state it: the data folder as ``${WARPMASK_DATA}``, the
    checkout as relative paths and the interpreter as ``python`` (not the paths of one machine)."""
    text = str(text).replace(sys.executable, "python")
    data = os.environ.get("WARPMASK_DATA")
    if data:
        text = text.replace(str(Path(data).resolve()), "${WARPMASK_DATA}").replace(data, "${WARPMASK_DATA}")
    root = str(REPO_ROOT)
    return text.replace(root + "/", "").replace(root, ".")


def command_line() -> str:
    """This process's command as it can be rerun: ``python -m MODULE ...`` where it was started so
    (a study module runs only as part of the package), else the script; with the WARPMASK_DATA it needs."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    launcher = ["-m", spec.name] if spec is not None and spec.name else [sys.argv[0]]
    env = "WARPMASK_DATA=/path/to/data " if "WARPMASK_DATA" in os.environ else ""
    return env + public_path(shlex.join([sys.executable, *launcher, *sys.argv[1:]]))


def run_header(device: str, **extra) -> dict:
    """The command, date, commit, device and machine of a run on the Warp ``device``, with ``extra`` entries."""
    return {
        "command": command_line(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": commit(),
        "provenance": provenance(),
        "device": device,
        "device_name": device_name(device),
        "machine": machine_info(),
        **extra,
    }


def load_average() -> list | None:
    """The 1, 5 and 15 minute load averages (the machine is shared: times are read against them)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


def median_time(fn, repeat: int) -> float:
    """The median wall time [s] of ``repeat`` calls of ``fn`` after one warm-up call, the device
    synchronised before and after each."""
    import warp as wp

    fn()
    times = []
    for _ in range(repeat):
        wp.synchronize()
        start = time.perf_counter()
        fn()
        wp.synchronize()
        times.append(time.perf_counter() - start)
    return float(statistics.median(times))


def study_env() -> dict:
    """The environment for a child ``python -m tools.STUDY``: the checkout on PYTHONPATH, so the
    package imports whatever the child's working folder."""
    path = [str(REPO_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path)}


def study_parser(doc: str, prog: str | None = None) -> argparse.ArgumentParser:
    """A study's argument parser: its module docstring as the help, ``prog`` as the command named in
    usage lines (``bench.py STUDY`` when run through tools/bench.py)."""
    return argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


# -- writing ------------------------------------------------------------------------------------
def write_text(path: Path, text: str) -> Path:
    """``text`` at ``path`` in one rename (folders made): a reader never sees half a file."""
    from warpmask.io.export import atomic_write

    return atomic_write(Path(path), lambda tmp: tmp.write_text(text))


def write_json(path: Path, data) -> Path:
    """``data`` as indented JSON at ``path``, atomically."""
    return write_text(path, json.dumps(data, indent=2))


def assemble_benchmarks(bench: Path = BENCH) -> Path:
    """``benchmarks.md`` beside the folder ``bench`` (docs/benchmarks.md by default): a header, every
    ``bench/section_*.md`` (each written by its study) and ``benchmarks_reading.md`` where there is one."""
    docs = Path(bench).parent
    parts = [
        "# Benchmarks\n\nEvery number here was measured by the script named with it; regenerate with the "
        "commands given (each study is also `python tools/bench.py STUDY`, and `python tools/bench.py render` "
        "rebuilds this page). Elsewhere: the fit's speed against error, `docs/fit_speed_error.md`; the gradients' "
        "error, time and memory, `docs/gradients.md`; the GPU runs, verbatim: "
        "`docs/bench/h100_exact_newton_session.md` (these numbers) and `docs/bench/h100_pcg_session.md` "
        "(the in-place PCG, before).\n",
        *(p.read_text().strip() + "\n" for p in sorted(Path(bench).glob("section_*.md"))),
    ]
    reading = docs / "benchmarks_reading.md"
    if reading.exists():
        parts.append(reading.read_text().strip() + "\n")
    out = docs / "benchmarks.md"
    out.write_text("\n".join(parts))
    return out


# -- reports ------------------------------------------------------------------------------------
def run_lines(header: dict, finished: bool) -> list:
    """The markdown lines of a study report naming its run: command, commit and date, device, and
    whether it has finished (a report is rewritten after every case)."""
    return [
        f"- command: `{header['command']}`",
        f"- commit: {header['commit']} ({header['provenance']}); date: {header['date']}",
        f"- device: {header['device']} ({header['device_name']}); " + ("finished" if finished else "**in progress**"),
    ]


def result_section_head(path: Path, header: dict) -> list:
    """The lines that open a study's section for one result file: the device as a heading, then
    the file, command, date and code, and the load averages where the run recorded them."""
    load = ""
    if "load_start" in header:
        load = f"; load average (1, 5, 15 min) {header['load_start']} at the start, {header.get('load_end')} at the end"
    return [
        f"### {header['device_name']}",
        "",
        f"- `{public_path(path)}`: `{header['command']}`; {header['date']}; code {header['provenance']}{load}",
        "",
    ]


def measure_cases(out: Path, data: dict, cases, measure) -> None:
    """``measure(*case)`` of each case in turn, appended to ``data["fits"]``: a case that raises is
    recorded with its error and the rest still run; ``data`` is rewritten to ``out`` after each."""
    for case in cases:
        try:
            row = measure(*case)
        except Exception as exc:
            row = {"case": case[0], "error": f"{type(exc).__name__}: {exc}"}
        data["fits"].append(row)
        print(json.dumps(row), flush=True)
        write_json(out, data)


def cell(value, spec: str) -> str:
    """A table cell: ``value`` formatted by ``spec``, '–' where there is none."""
    return "–" if value is None else format(value, spec)


# -- comparisons --------------------------------------------------------------------------------
def nrmse(value, reference) -> float:
    """The paper's normalised RMSE (Sec. 4.1, against Abaqus): map the reference's range onto
    [0, 1], then the RMS difference (unitless)."""
    import numpy as np

    value, reference = np.asarray(value, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    lo, hi = reference.min(), reference.max()
    return float(np.sqrt(np.mean(((value - reference) / (hi - lo)) ** 2)))


# -- faces --------------------------------------------------------------------------------------
def face_mapping(path: Path, data_root: Path | None) -> dict:
    """The scene a user writes for a face file and the full-face template (nothing else)."""
    path = path.resolve()
    text = str(path)
    if data_root is not None:
        try:
            text = "${WARPMASK_DATA}/" + path.relative_to(data_root.resolve()).as_posix()
        except ValueError:
            pass
    return {
        "scene": {"name": f"{path.stem}-full-face"},
        "face": {"path": text},
        "cushion": {"template": "full-face"},
    }


def case_scene(label: str, face: bool):
    """The scene ``label`` (a shipped name or a file), or with ``face`` the full-face template on
    the shared face ``$WARPMASK_DATA/faces/<label>.ply``."""
    from warpmask.io.paths import data_root
    from warpmask.io.scene import load_scene, scene_from_mapping

    if not face:
        return load_scene(label)
    root = data_root()
    if root is None:
        raise FileNotFoundError(f"face {label}: no data folder (set WARPMASK_DATA)")
    return scene_from_mapping(face_mapping(root / "faces" / f"{label}.ply", root))


def list_cases(faces_dir: Path | None, data_root: Path | None, shipped=SHIPPED) -> list[dict]:
    """The shipped scenes, then every ``faces_dir/*.ply`` with the full-face template; a missing
    folder or an empty one is a case of its own (recorded as missing input, not silently left out)."""
    cases = [{"label": name, "kind": "shipped scene", "scene": name} for name in shipped]
    if faces_dir is None:
        missing = "no faces folder: set WARPMASK_DATA or pass --faces-dir"
        cases.append({"label": "faces/*.ply", "kind": "face file", "missing": missing})
        return cases
    plys = sorted(faces_dir.glob("*.ply"))
    if not plys:
        cases.append({"label": f"{faces_dir}/*.ply", "kind": "face file", "missing": f"no .ply files in {faces_dir}"})
    for ply in plys:
        mapping = face_mapping(ply, data_root)
        cases.append({"label": ply.stem, "kind": "face file", "face_file": str(ply), "mapping": mapping})
    return cases


# -- baselines ------------------------------------------------------------------------------------
def baseline_candidates(scene, setup, device: str) -> list:
    """The cushions a design of ``scene`` (placed as ``setup``) is set beside: the scene's cushion
    as placed (``generic``), the ``inverted-face`` cushion and, for a scene on the paper's data
    where WARPMASK_DATA holds it, the paper's shipped design fitted by our swept surface (``paper``)."""
    from warpmask.commands.compare import Candidate, inverted_face_design, reference_candidate
    from warpmask.commands.placement import scene_face
    from warpmask.face.distance import FaceQuery

    out = [
        Candidate(label="generic", design=setup.design, source="the scene's cushion as placed"),
        Candidate(
            label="inverted-face",
            design=inverted_face_design(setup.design, FaceQuery(setup.face, device)),
            source="Martelly et al. 2021",
        ),
    ]
    data = os.environ.get("WARPMASK_DATA")
    if scene.cushion.paper_data is not None and data:
        paper = reference_candidate(
            scene.cushion.paper_data,
            FaceQuery(scene_face(scene), device),
            Path(data).joinpath(*PAPER_SURFACE),
            thickness=setup.design.thickness,
            device=device,
        )
        paper.label = "paper"
        out.append(paper)
    return out
