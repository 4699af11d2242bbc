"""The recorders a run asks for, behind one ``step`` / ``close``.

The Rerun and USD writers are imported here only when asked for, so ``import warpmask`` needs
neither ``rerun`` nor ``pxr``.
"""

from __future__ import annotations

from pathlib import Path

from warpmask.records.frame import Recorder, RecordError, RecordFrame, RecordScene, frame_from_evaluation, record_scene
from warpmask.therapy.settings import CMH2O_MPA

USD_SUFFIXES = (".usd", ".usda", ".usdc")


class Recorders:
    """Several writers behind one ``step`` / ``close``; a no-op when empty.  The first frame
    begins the record (it sets the pressure colour scale)."""

    def __init__(self, writers: list[Recorder], setup):
        self.writers = writers
        self.setup = setup
        self.scene: RecordScene | None = None

    def __bool__(self) -> bool:
        return bool(self.writers)

    def step(self, frame: RecordFrame) -> None:
        if not self.writers:
            return
        if self.scene is None:
            self.scene = record_scene(self.setup, pressure=frame.pressure[0])
            for w in self.writers:
                w.begin(self.scene)
        for w in self.writers:
            w.step(frame)

    def on_step(self, record) -> None:
        """The optimiser's ``on_step``: record an accepted step (a :class:`StepRecord`)."""
        if self.writers:
            therapy = self.setup.scene.therapy
            air = None if therapy is None else therapy.pressure * CMH2O_MPA
            self.step(
                frame_from_evaluation(
                    record.step,
                    record.evaluation,
                    surface_grid=self.setup.model.topology.surface_grid,
                    air_pressure=air,
                )
            )

    def close(self) -> dict:
        """Close every writer; returns {kind: path or address} of what was written."""
        files = {}
        for w in self.writers:
            files.update(w.close())
        return files


def check_record_paths(*, rerun=None, usd=None) -> None:
    """A clear error for record file names the writers cannot take (before a long run starts)."""
    if usd is not None and Path(usd).suffix.lower() not in USD_SUFFIXES:
        raise RecordError(
            f"--usd {usd}: a USD stage needs one of the suffixes {', '.join(USD_SUFFIXES)} (e.g. "
            f"{Path(usd).with_suffix('.usda')})"
        )
    if rerun is not None and Path(rerun).suffix.lower() != ".rrd":
        raise RecordError(f"--rerun {rerun}: a Rerun recording is a .rrd file (e.g. {Path(rerun).with_suffix('.rrd')})")


def open_recorders(
    setup,
    *,
    kind: str,
    rerun: str | None = None,
    rerun_spawn: bool = False,
    rerun_connect: str | None = None,
    usd: str | None = None,
) -> Recorders:
    """The writers asked for a run (``kind`` "fit" or "design") of ``setup``: Rerun (a ``.rrd``
    file, a spawned viewer, a viewer at a gRPC address, any together) and a USD stage
    (``.usd``, ``.usda`` or ``.usdc``)."""
    writers = []
    check_record_paths(rerun=rerun, usd=usd)
    if rerun is not None or rerun_spawn or rerun_connect is not None:
        try:
            from warpmask.records.rerun import RerunRecorder
        except ImportError as exc:
            raise RecordError(
                f"Rerun records need the rerun-sdk package ({exc}); install it with `pip install rerun-sdk`"
            ) from None
        writers.append(
            RerunRecorder(f"warpmask {kind} {setup.scene.name}", path=rerun, spawn=rerun_spawn, connect=rerun_connect)
        )
    if usd is not None:
        try:
            from warpmask.records.usd import UsdRecorder
        except ImportError as exc:
            raise RecordError(
                f"USD records need the usd-core package ({exc}); install it with `pip install usd-core`"
            ) from None
        writers.append(UsdRecorder(Path(usd)))
    return Recorders(writers, setup)
