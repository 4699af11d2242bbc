"""What the command-line actions share: scene overrides from flags, designs read from files,
records opened from flags, the one-line reports and the progress bars (on stderr).

Every function here takes the parsed command line (an ``argparse.Namespace`` from
:func:`warpmask.cli.build_parser`); units are those of the flags (mm, N, MPa, cmH2O).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import warp as wp

from warpmask.commands.checks import FlagError
from warpmask.io.design_file import load_design
from warpmask.records.recorders import check_record_paths, open_recorders
from warpmask.therapy.settings import TherapySettings
from warpmask.therapy.tissue import TissueSettings


def check_records(args) -> None:
    """A clear error for ``--rerun`` / ``--usd`` names the writers cannot take, before any work."""
    check_record_paths(rerun=args.rerun, usd=args.usd)


def open_records(args, setup, kind: str):
    """The recorders ``--rerun``, ``--rerun-spawn``, ``--rerun-connect`` and ``--usd`` ask for."""
    return open_recorders(
        setup, kind=kind, rerun=args.rerun, rerun_spawn=args.rerun_spawn, rerun_connect=args.rerun_connect, usd=args.usd
    )


def with_therapy(scene, args):
    """The scene with ``--pressure`` and ``--strap-force`` put into its [therapy] table and
    ``--tissue E_T H`` into its [tissue] table."""
    if args.tissue is not None:
        young, thickness = args.tissue  # both positive (the command line's types)
        if young > 10.0:
            raise FlagError(
                f"--tissue {young:g} {thickness:g}: give the layer's Young's modulus in MPa (0-10, skin and fat "
                "0.005-0.5) and its thickness in mm"
            )
        scene = replace(scene, tissue=TissueSettings(young=young, thickness=thickness))
    if args.pressure is None and args.strap_force is None:
        return scene
    therapy = scene.therapy or TherapySettings()
    changes = {k: v for k, v in (("pressure", args.pressure), ("strap_force", args.strap_force)) if v is not None}
    return replace(scene, therapy=replace(therapy, **changes))


def therapy_line(t: dict) -> str:
    """One line on a therapy fit: the seal and the two searches."""
    seal, high, least = t["seal"], t["highest_sealed_pressure"], t["least_sealing_strap_force"]
    strap = "the scene's fixed frame" if high["strap_force_N"] is None else f"{high['strap_force_N']:.3g} N strap"
    verdict = (
        "seals"
        if seal["sealed"]
        else f"leaks at {seal['unsealed_profiles']} profiles (weakest t = {seal['weakest_t']:.2f})"
    )
    return (
        f"  therapy: at {seal['air_pressure_cmH2O']:.3g} cmH2O the cushion {verdict}, least margin "
        f"{seal['min_margin_cmH2O']:.3g} cmH2O; "
        f"highest sealed pressure with {strap} {high['value_cmH2O']:.3g} cmH2O ({high['status']}); "
        f"least strap force sealing {least['pressure_cmH2O']:.3g} cmH2O {least['value_N']:.3g} N ({least['status']})"
    )


def placement_line(p: dict) -> str:
    """One line on the size and placement chosen before the design."""
    chosen = next(r for r in p["candidates"] if r["size"] == p["size"])
    start, end = chosen["start"], chosen["end"]
    shift = ", ".join(f"{x:+.2f}" for x in p["translation_mm"])
    tilt = ", ".join(f"{np.degrees(x):+.2f}" for x in p["tilt_rad"])
    return (
        f"  placement: {p['size']} size, moved ({shift}) mm and tilted ({tilt}) deg about (lateral, up, out); "
        f"peak pressure {start['peak_pressure_MPa']:.3g} -> {end['peak_pressure_MPa']:.3g} MPa, "
        f"E_leak {start['E_leak']:.4g} -> {end['E_leak']:.4g} ({p['seconds']:.1f} s)"
    )


def design_from_file(path):
    """The cushion of a design.json given on the command line, or None."""
    return None if path is None else load_design(path)


def reported_measures(path):
    """{E_leak, E_comf} a design.json's run ended with (weighted over its faces), or None."""
    if path is None:
        return None
    table = json.loads(Path(path).read_text()).get("table1")
    return None if table is None else {"E_leak": table["optimised_E_leak"], "E_comf": table["optimised_E_comf"]}


class ProgressBar:
    """A one-line progress bar on stderr, redrawn in place."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.drawn = False  # a line is on the screen, not yet ended

    def draw(self, label: str, fraction: float, text: str) -> None:
        done = int(30 * min(max(fraction, 0.0), 1.0))
        self.stream.write(f"\r{label} [{'#' * done}{'.' * (30 - done)}] {text}")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        """End the bar's line (once: a later note or close starts on a line of its own)."""
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False


class DesignProgress(ProgressBar):
    """A design's steps done and its current objective."""

    def __init__(self, total: int, stream=None):
        super().__init__(stream)
        self.total = total
        self.first = None

    def __call__(self, record) -> None:
        terms = record.evaluation.terms[0]
        if self.first is None:
            self.first = terms
        change = [
            f"{name} {100.0 * (terms[key] / self.first[key] - 1.0):+.0f}%"
            for name, key in (("E_leak", "E_leak"), ("E_comf", "E_comf"))
            if self.first[key]
        ]
        self.draw(
            "design",
            record.step / max(self.total, 1),
            f"step {record.step}/{self.total} E {record.objective:.4g} ({', '.join(change)}) {record.seconds:.1f} s",
        )


class BatchProgress(ProgressBar):
    """Faces finished / total, failures, and the current batch's optimisation step."""

    def __init__(self, stream=None):
        super().__init__(stream)
        self.total = self.done = self.failed = 0
        self.step_text = ""

    def start(self, total: int, already: int) -> None:
        self.total, self.done = total, already
        self._draw()

    def face(self, ok: bool) -> None:
        self.done += 1
        self.failed += not ok
        self.step_text = ""
        self._draw()

    def step(self, step: int, total: int) -> None:
        text = f", batch at step {step}/{total}"
        if text != self.step_text:  # every face of the batch reports its steps
            self.step_text = text
            self._draw()

    def _draw(self) -> None:
        self.draw(
            "batch",
            self.done / max(self.total, 1),
            f"{self.done}/{self.total} faces ({self.failed} failed{self.step_text})   ",
        )


def face_notes(setup, quiet: bool) -> None:
    """One line on stderr per face of ``setup`` whose units were found from its size or that was
    turned into the head frame (none when quiet)."""
    if quiet:
        return
    for face in setup.faces:
        for note in face.notes:
            print(f"warpmask: note: {note}", file=sys.stderr, flush=True)


def stage_notes(command: str, quiet: bool, bar: ProgressBar | None = None):
    """An ``on_stage(text)`` callback: one line ``command: text`` on stderr per stage (none when
    quiet), after ending the line of ``bar`` if it has one."""

    def note(text: str) -> None:
        if quiet:
            return
        if bar is not None:
            bar.close()
        print(f"{command}: {text}", file=sys.stderr, flush=True)

    return note


#: Warp's start-up line on a machine without an NVIDIA driver: noise where the CPU is the device.
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


def init_warp(verbose: bool = False) -> None:
    """Start Warp quietly (its banner and module loads are not our output); its native start-up
    messages pass through but the missing-driver warning, unless ``verbose``."""
    wp.config.log_level = wp.LOG_WARNING
    wp.config.quiet = not verbose
    if verbose:
        wp.init()
        return
    sys.stderr.flush()
    with tempfile.TemporaryFile(mode="w+") as caught:
        saved = os.dup(2)
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        for line in caught:
            if _NO_DRIVER not in line:
                sys.stderr.write(line)
