"""Rerun records of a fit or a design (imported only when a Rerun record is asked for).

Entity paths (``{p}`` is empty for one face and ``expression_k/`` for design k of several):

=================================  =========================================================
``world/{p}face``                  the face scan (static)
``world/{p}cushion/rest``          rest shell per step (positions; triangles logged once)
``world/{p}cushion/deformed``      equilibrium shell per step, vertex colours = contact pressure
``world/{p}cushion/connector``     the fixed connector nodes (static)
``world/{p}cushion/contact_force`` contact force arrows per step (``ARROW_MM_PER_N`` mm per N)
``terms/{p}NAME``                  objective terms per step (E_leak, E_comf, E_regu, ...)
``margins/{p}NAME``                constraint margins per step (>= 0 holds)
``solve/{p}relative_residual``     and ``solve/{p}max_penetration_mm`` per step
``profiles/{p}force_sum``          F_j [N^2] along the trajectory per step (bar chart)
``profiles/{p}area_sum``           S_j [mm^2] along the trajectory per step (bar chart)
``profiles/{p}seal_margin``        with [therapy]: seal margin [cmH2O] per profile (bar chart)
``world/{p}cushion/weakest_seal``  with [therapy]: the pressure peak of the weakest profile
``legend``                         units and the pressure colour scale (text)
=================================  =========================================================

Time line ``step`` (sequence): the optimisation step, 0 = the initial design.  The view is
right-handed, +Y up, millimetres.  Triangles and the face are logged once; later steps send
only positions and colours, so a long design's recording grows by about 30 bytes per node and
step.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from warpmask.records.frame import (
    ARROW_MM_PER_N,
    FACE_COLOUR,
    REST_COLOUR,
    Recorder,
    RecordFrame,
    RecordScene,
    pressure_colours,
)

DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"


def viewer_url(address: str) -> str:
    """A gRPC URL from ``host:port`` or a full ``rerun+http://...`` URL."""
    if "://" in address:
        return address
    return f"rerun+http://{address}/proxy"


def blueprint() -> rrb.Blueprint:
    """The 3-D view beside the time series of the terms, margins and solve, and the profiles."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="cushion on the face", origin="world"),
                rrb.TextDocumentView(name="legend", origin="legend"),
                row_shares=[5, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="objective terms", origin="terms"),
                rrb.TimeSeriesView(name="constraint margins", origin="margins"),
                rrb.TimeSeriesView(name="solve", origin="solve"),
                rrb.BarChartView(name="F_j along the trajectory [N^2]", origin="profiles/force_sum"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunRecorder(Recorder):
    """Writes a ``.rrd`` file (renamed into place on close) and/or streams to a viewer."""

    def __init__(self, application: str, *, path=None, spawn: bool = False, connect: str | None = None):
        self.path = None if path is None else Path(path)
        self.partial = None
        self.targets = {}
        self.rec = rr.RecordingStream(application)
        bp = blueprint()
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Written under a visible name with a note beside it, renamed into place on close: a
            # killed run leaves NAME.partial.rrd (readable up to its last step) and the note says so.
            self.partial = self.path.with_name(f"{self.path.stem}.partial.rrd")
            self.note = self.path.with_name(f"{self.path.stem}.partial.txt")
            self.note.write_text(
                f"{self.partial.name} is the Rerun recording of a warpmask run still going, or killed before it ended; "
                f"a finished run renames it to {self.path.name} and deletes this note. Open it with `rerun "
                f"{self.partial.name}`.\n"
            )
            sinks.append(rr.FileSink(str(self.partial)))
            self.targets["rerun"] = str(self.path)
        if spawn:
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink(DEFAULT_VIEWER_URL))
            self.targets["rerun_viewer"] = DEFAULT_VIEWER_URL
        if connect is not None:
            url = viewer_url(connect)
            if url != self.targets.get("rerun_viewer"):
                sinks.append(rr.GrpcSink(url))
            self.targets["rerun_viewer"] = url
        self.rec.set_sinks(*sinks, default_blueprint=bp)
        self.scene: RecordScene | None = None
        self.steps = 0

    def begin(self, scene: RecordScene) -> None:
        self.scene = scene
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
        rec.log("legend", rr.TextDocument(scene.legend(), media_type=rr.MediaType.MARKDOWN), static=True)
        for d, (name, vertices, triangles) in enumerate(scene.faces):
            p = _prefix(scene, d)
            rec.log(
                f"world/{p}face",
                rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, albedo_factor=FACE_COLOUR),
                static=True,
            )
            rec.log(
                f"world/{p}cushion/connector",
                rr.Points3D(scene.connector, colors=[220, 40, 40], radii=0.3),
                static=True,
            )

    def step(self, frame: RecordFrame) -> None:
        scene, rec = self.scene, self.rec
        rec.set_time("step", sequence=frame.step)
        first = self.steps == 0
        v = scene.vertices
        for d in range(scene.design_count):
            p = _prefix(scene, d)
            colours = pressure_colours(frame.pressure[d][v], scene.pressure_scale)
            if first:
                rec.log(
                    f"world/{p}cushion/rest",
                    rr.Mesh3D(
                        vertex_positions=frame.rest[d][v], triangle_indices=scene.triangles, albedo_factor=REST_COLOUR
                    ),
                )
                rec.log(
                    f"world/{p}cushion/deformed",
                    rr.Mesh3D(
                        vertex_positions=frame.deformed[d][v], triangle_indices=scene.triangles, vertex_colors=colours
                    ),
                )
            else:
                rec.log(f"world/{p}cushion/rest", rr.Mesh3D.from_fields(vertex_positions=frame.rest[d][v]))
                rec.log(
                    f"world/{p}cushion/deformed",
                    rr.Mesh3D.from_fields(vertex_positions=frame.deformed[d][v], vertex_colors=colours),
                )
            nodes = v[scene.contact]
            force = frame.contact_force[d][nodes]
            touching = np.linalg.norm(force, axis=1) > 0.0
            rec.log(
                f"world/{p}cushion/contact_force",
                rr.Arrows3D(
                    origins=frame.deformed[d][nodes][touching],
                    vectors=ARROW_MM_PER_N * force[touching],
                    colors=[240, 140, 20],
                ),
            )
            for name, value in frame.terms[d].items():
                rec.log(f"terms/{p}{name}", rr.Scalars(float(value)))
            if frame.objective is not None and d == 0:
                rec.log("terms/objective", rr.Scalars(frame.objective))
            for name, value in (frame.margins[d] if frame.margins else {}).items():
                rec.log(f"margins/{p}{name}", rr.Scalars(float(value)))
            for name, value in (frame.solve[d] if frame.solve else {}).items():
                rec.log(f"solve/{p}{name}", rr.Scalars(float(value)))
            rec.log(f"profiles/{p}force_sum", rr.BarChart(frame.force_sum[d]))
            rec.log(f"profiles/{p}area_sum", rr.BarChart(frame.area_sum[d]))
            if frame.seal_margin is not None:
                rec.log(f"profiles/{p}seal_margin", rr.BarChart(frame.seal_margin[d]))
                rec.log(
                    f"world/{p}cushion/weakest_seal",
                    rr.Points3D(frame.seal_weakest[d][None], colors=[230, 30, 200], radii=1.5),
                )
        self.steps += 1

    def close(self) -> dict:
        self.rec.flush()
        self.rec.disconnect()
        if self.partial is not None and self.partial.exists():
            os.replace(self.partial, self.path)
            self.note.unlink(missing_ok=True)
        return dict(self.targets)


def _prefix(scene: RecordScene, design: int) -> str:
    p = scene.prefix(design)
    return f"{p}/" if p else ""
