"""Records of a fit or a design: one frame per optimisation step, to Rerun and to USD.

A :class:`RecordScene` holds what does not change during a run (the faces, the cushion's
boundary triangles, the connector nodes, the pressure colour scale); a :class:`RecordFrame` holds
one step (rest and deformed shells, contact pressure and forces, the objective terms, constraint
margins, the solve report and, with a scene's ``[therapy]``, the seal margin along the
trajectory [cmH2O] and the weakest place).  A :class:`Recorder` writes them: the Rerun and USD
writers (:mod:`warpmask.records.rerun`, :mod:`warpmask.records.usd`) are its implementations, and
:func:`warpmask.records.recorders.open_recorders` opens the ones a command line asks for.

Units: positions [mm], forces [N], pressure [MPa].  Pressure colours are a fixed scale for the
whole run, from 0 to :attr:`RecordScene.pressure_scale` (:func:`colour_scale`: the initial
design's 98th percentile of the contact pressure, rounded up to 1, 2 or 5 x 10^k MPa, so that a
few peak nodes do not wash the picture out): a five-stop viridis ramp (dark purple = 0, yellow
= the scale's top, values above it clipped), with nodes out of contact (zero pressure) light grey.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from warpmask.therapy.seal import seal_report
from warpmask.therapy.settings import CMH2O_MPA

#: Viridis at 0, 1/4, 1/2, 3/4 and 1 (sRGB, 0-255); colours are interpolated linearly between.
PRESSURE_RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
NO_CONTACT_COLOUR = np.array([200, 200, 200], dtype=np.uint8)
REST_COLOUR = np.array([150, 170, 200], dtype=np.uint8)
FACE_COLOUR = np.array([230, 200, 180], dtype=np.uint8)
#: Contact force arrows in the 3-D view: millimetres of arrow per newton.
ARROW_MM_PER_N = 20.0


class RecordError(ValueError):
    """A record cannot be written as asked (a bad file name, a missing optional package)."""


def nice_ceiling(value: float) -> float:
    """The smallest 1, 2 or 5 x 10^k at or above ``value`` (> 0)."""
    if not np.isfinite(value) or value <= 0.0:
        return 1e-3
    exponent = np.floor(np.log10(value))
    for mantissa in (1.0, 2.0, 5.0, 10.0):
        if mantissa * 10.0**exponent >= value * (1.0 - 1e-12):
            return float(mantissa * 10.0**exponent)
    return float(10.0 ** (exponent + 1))


def colour_scale(pressure: np.ndarray) -> float:
    """Top of the pressure colour scale [MPa]: the 98th percentile of the nonzero pressures,
    rounded up by :func:`nice_ceiling`."""
    p = np.asarray(pressure, dtype=np.float64).ravel()
    p = p[p > 0.0]
    return nice_ceiling(float(np.percentile(p, 98.0))) if p.size else nice_ceiling(0.0)


def pressure_colours(pressure: np.ndarray, scale: float) -> np.ndarray:
    """(N,) pressure [MPa] -> (N, 3) uint8 sRGB on the fixed scale [0, ``scale``] MPa."""
    p = np.clip(np.asarray(pressure, dtype=np.float64) / scale, 0.0, 1.0) * (len(PRESSURE_RAMP) - 1)
    lo = np.minimum(np.floor(p).astype(int), len(PRESSURE_RAMP) - 2)
    w = (p - lo)[:, None]
    rgb = (1.0 - w) * PRESSURE_RAMP[lo] + w * PRESSURE_RAMP[lo + 1]
    colours = np.rint(rgb).astype(np.uint8)
    colours[np.asarray(pressure) <= 0.0] = NO_CONTACT_COLOUR
    return colours


@dataclass(kw_only=True)
class RecordScene:
    """What stays fixed during a run.

    ``vertices`` (V,) int: the cushion nodes on its closed boundary (interior nodes are not
    drawn); ``triangles`` (B, 3) int32 index into them.  ``fixed`` (K,) int indexes them too (the
    connector nodes).  ``faces``: one (name, vertices (F, 3) [mm], triangles (T, 3)) per design.
    """

    name: str
    faces: list
    vertices: np.ndarray
    triangles: np.ndarray
    fixed: np.ndarray
    contact: np.ndarray  # (C,) indices into vertices of the contact-surface nodes (not the connector)
    surface_grid: np.ndarray  # (n_t, n_u) node ids of the contact surface
    connector: np.ndarray  # (K, 3) [mm] connector node positions (they never move)
    pressure_scale: float = 1e-3  # [MPa] top of the colour scale (higher values clipped)

    @property
    def design_count(self) -> int:
        return len(self.faces)

    def prefix(self, design: int) -> str:
        """Path part of one design: empty for a single face, ``expression_k`` for several."""
        return "" if self.design_count == 1 else f"expression_{design}"

    def legend(self) -> str:
        return (
            f"# {self.name}\n\n"
            f"Units: mm, N, MPa.  Deformed cushion coloured by contact pressure on a fixed scale "
            f"0 to {self.pressure_scale:g} MPa (viridis: dark purple = 0, yellow = {self.pressure_scale:g} MPa "
            f"and above); light grey: not in contact.  Rest cushion: pale blue.  Red points: the connector "
            f"nodes (fixed).  Arrows: contact force on each contact node, {ARROW_MM_PER_N:g} mm per N.  "
            f"Time line `step`: optimisation step (0 = the initial design)."
        )


@dataclass(kw_only=True)
class RecordFrame:
    """One step of a run; arrays have a leading design axis D."""

    step: int
    rest: np.ndarray  # (D, N, 3) [mm]
    deformed: np.ndarray  # (D, N, 3) [mm]
    pressure: np.ndarray  # (D, N) [MPa]
    contact_force: np.ndarray  # (D, N, 3) [N] force of the face on each node (the elastic force's opposite)
    force_sum: np.ndarray  # (D, n_t) F_j [N^2]
    area_sum: np.ndarray  # (D, n_t) S_j [mm^2]
    terms: list  # per design: name -> value (E_leak, E_comf, ...)
    margins: list = field(default_factory=list)  # per design: constraint name -> margin (>= 0 holds)
    solve: list = field(default_factory=list)  # per design: relative_residual, max_penetration_mm
    objective: float | None = None
    # (D, n_t) [cmH2O] peak contact pressure - air pressure per profile (with [therapy]).
    seal_margin: np.ndarray | None = None
    seal_weakest: np.ndarray | None = None  # (D, 3) [mm] the pressure peak of each design's weakest profile


def _seal(surface_grid: np.ndarray, pressure: np.ndarray, deformed: np.ndarray, air_pressure: float | None) -> dict:
    """The frame's seal fields (:mod:`warpmask.therapy.seal`) at ``air_pressure`` [MPa]; {} without therapy."""
    if air_pressure is None:
        return {}

    reports = [seal_report(surface_grid, pressure[d], deformed[d], air_pressure) for d in range(pressure.shape[0])]
    return {
        "seal_margin": np.stack([r.margin / CMH2O_MPA for r in reports]),
        "seal_weakest": np.stack([r.weakest_point for r in reports]),
    }


def record_scene(setup, *, pressure: np.ndarray) -> RecordScene:
    """The fixed part of a record of ``setup``'s model; ``pressure`` (N,) [MPa] sets the colour scale."""
    model = setup.model
    topo = model.topology
    vertices = np.unique(topo.boundary_faces)
    remap = np.full(model.node_count, -1, dtype=np.int64)
    remap[vertices] = np.arange(vertices.size)
    rest = model.rest_numpy(0)
    fixed_nodes = np.flatnonzero(topo.fixed)
    return RecordScene(
        name=f"{setup.scene.name}: {setup.design.name}",
        faces=[(f.name, f.vertices, f.triangles) for f in setup.faces],
        vertices=vertices,
        triangles=remap[topo.boundary_faces].astype(np.int32),
        fixed=remap[fixed_nodes],
        contact=remap[np.unique(topo.surface_grid[:, 1:])],  # the connector column carries the mount's reaction
        surface_grid=topo.surface_grid,
        connector=rest[fixed_nodes],
        pressure_scale=colour_scale(pressure),
    )


def frame_from_evaluation(
    step: int, evaluation, *, surface_grid: np.ndarray | None = None, air_pressure: float | None = None
) -> RecordFrame:
    """The frame of one accepted design evaluation (:class:`~warpmask.design.map.Evaluation`);
    with ``air_pressure`` [MPa] (and the model's ``surface_grid``) its seal margins too."""
    m = evaluation.measures
    report = evaluation.report
    pressure, deformed = np.stack([k.pressure for k in m]), evaluation.positions.numpy()
    return RecordFrame(
        **_seal(surface_grid, pressure, deformed, air_pressure),
        step=step,
        rest=evaluation.rest.numpy(),
        deformed=deformed,
        pressure=pressure,
        contact_force=-evaluation.forces.numpy(),
        force_sum=np.stack([k.force_sum for k in m]),
        area_sum=np.stack([k.area_sum for k in m]),
        terms=[{k: v for k, v in t.items() if v is not None} for t in evaluation.terms],
        margins=[dict(mg) for mg in evaluation.margins],
        solve=[
            {
                "relative_residual": float(report.relative_residual[d]),
                "max_penetration_mm": float(report.max_penetration[d]),
            }
            for d in range(len(m))
        ],
        objective=float(evaluation.objective),
    )


def frame_from_fit(result) -> RecordFrame:
    """The single frame of a fit (:class:`~warpmask.commands.fit.FitResult`)."""
    m = result.measures
    report = result.report
    terms = {"E_leak": m.e_leak, "V_force": m.v_force, "V_contact": m.v_contact, "total_force_N": m.total_force}
    if m.e_comf is not None:
        terms["E_comf"] = m.e_comf
    seal = {}
    if result.therapy is not None:
        report0 = result.therapy.seals[0]
        seal = {"seal_margin": report0.margin[None] / CMH2O_MPA, "seal_weakest": report0.weakest_point[None]}
        terms["seal_min_margin_cmH2O"] = report0.min_margin / CMH2O_MPA
    return RecordFrame(
        **seal,
        step=0,
        rest=(result.setup.model.rest_numpy(0) if result.therapy is None else result.therapy.fit.rest.numpy()[0])[None],
        deformed=result.deformed[None],
        pressure=m.pressure[None],
        contact_force=-result.forces[None],
        force_sum=m.force_sum[None],
        area_sum=m.area_sum[None],
        terms=[terms],
        solve=[
            {
                "relative_residual": float(report.relative_residual[0]),
                "max_penetration_mm": float(report.max_penetration[0]),
            }
        ],
    )


class Recorder(ABC):
    """A writer of a run's record: :meth:`begin` once with the fixed scene, :meth:`step` once per
    frame (an optimisation step, or the one frame of a fit), :meth:`close` at the end."""

    @abstractmethod
    def begin(self, scene: RecordScene) -> None:
        """Write what stays fixed during the run."""

    @abstractmethod
    def step(self, frame: RecordFrame) -> None:
        """Write one frame."""

    @abstractmethod
    def close(self) -> dict:
        """Finish the record; returns {kind: path or address} of what was written."""
