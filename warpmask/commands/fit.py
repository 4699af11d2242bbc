"""Fit a scene's cushion onto its face and write the results (``warpmask fit``).

``fit.json`` holds the measures, the solve report (residual, penetration, iterations, time), the
device and its ``device_work`` (kernel and graph launches, copies and fills, host read-backs:
:mod:`warpmask.sim.counters`); ``deformed.ply`` the deformed shell with a per-vertex ``pressure`` [MPa] attribute.
``fit.npz`` (``--dump``) holds exactly these arrays: the input other tools rely on, and all it
takes to evaluate the solved energy (and so re-solve the fit) without the library:

========================  =============  ==================================================
``rest``                  (N, 3) f8      rest node positions X [mm]
``deformed``              (N, 3) f8      equilibrium positions x [mm]
``tets``                  (M, 4) i4      positively oriented tets
``fixed``                 (N,) bool      connector nodes (held at X)
``face_vertices``         (F, 3) f8      the rigid face used for contact [mm]
``face_triangles``        (T, 3) i4      its triangles (counter-clockwise from outside)
``young``                 () f8          Young's modulus E [MPa]
``poisson``               () f8          Poisson's ratio
``material_model``        () str         ``linear`` or ``neo-hookean`` (the elastic energy U)
``contact_weight``        () f8          w_c [N/mm], the scene's penalty weight
``contact_weights``       (N,) f8        w_i [N/mm] per node as solved (a ``[tissue]`` layer's)
``contact_grid``          (I, J, K) f8   phi's samples [mm]: the exact signed distance to the face
                                         within ``contact_grid_exact_mm`` of it (beyond, coarser)
``contact_grid_origin``   (3,) f8        position of sample (0, 0, 0) [mm]
``contact_grid_spacing``  () f8          h [mm]
``contact_grid_exact_mm`` () f8          samples this near the face [mm] are exact (inf: all)
``contact_rim_value``     () f8          samples >= it lie by the scan's open rim: no contact
``load``                  (N, 3) f8      the therapy pressure's nodal forces [N] (zeros without)
``surface_grid``          (n_t, n_u) i4  contact-surface node ids (row j = profile at t_j)
``forces``                (N, 3) f8      -dU/dx + load at the equilibrium [N]
========================  =============  ==================================================

The solved energy [N mm] is E(x) = U(x) - load . (x - X) + sum_free w_i min(phi(x_i), 0)^2 over
the free nodes, x_i = X_i on the fixed ones.  U is 1/2 (x - X)^T K (x - X) for ``linear`` (K the
linear-elastic stiffness of the tets, E and nu as given) and the compressible Neo-Hookean energy
of :mod:`warpmask.kernels.neohookean` otherwise.  phi is the tricubic Catmull-Rom interpolant of
``contact_grid``: with g = (x - origin) / h, (i, j, k) = floor(g) and f = g - (i, j, k),
phi(x) = sum_{a,b,c = 0..3} w_a(f_0) w_b(f_1) w_c(f_2) grid[i - 1 + a, j - 1 + b, k - 1 + c],
w(t) = ((-t^3 + 2t^2 - t), (3t^3 - 5t^2 + 2), (-3t^3 + 4t^2 + t), (t^3 - t^2)) / 2; a node whose
4^3 stencil leaves the grid or holds a rim sample feels no contact.  ``tests/test_fit_file.py``
re-solves a dumped fit from the file alone with its own NumPy stiffness and interpolant.

With a scene's ``[therapy]`` table, ``fit.json`` also has a ``therapy`` section: the pressure
and strap force, the frame offset and strap balance, the seal check (margin per profile, the
weakest place), the highest sealed pressure [cmH2O] and the least sealing strap force [N]
(:mod:`warpmask.therapy.seal`); ``rest`` is then the rest shell at the solved frame position and
``load`` the pressure's forces of the last solve (a follower load: taken on the positions of the
solve before).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from warpmask.commands.placement import SceneSetup
from warpmask.io.export import atomic_write, write_deformed
from warpmask.sim.counters import DeviceWork, count_device_work
from warpmask.sim.measures import Measures, compute_measures
from warpmask.sim.solver import SolveReport, SolverQuasiStatic, SolverSettings
from warpmask.therapy.seal import TherapyOutcome, therapy_outcome
from warpmask.therapy.tissue import apply_tissue


@dataclass(kw_only=True)
class FitResult:
    setup: SceneSetup
    settings: SolverSettings
    report: SolveReport
    deformed: np.ndarray  # (N, 3) [mm]
    forces: np.ndarray  # (N, 3) [N]
    measures: Measures
    therapy: TherapyOutcome | None = None  # the scene's [therapy]: pressure, strap force, seal
    contact: dict | None = None  # the contact field and weights as solved (fit.npz's contact_* arrays)
    device_work: DeviceWork | None = None  # the fit's launches and read-backs (sim.counters)


def solver_settings(base: SolverSettings, **overrides) -> SolverSettings:
    """``base`` (a scene's solver settings) with the overrides that are not None."""
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


def fit(setup: SceneSetup, settings: SolverSettings) -> FitResult:
    """Solve the equilibrium of the scene's cushion and measure it; with the scene's
    ``[therapy]``, under its pressure and strap force, with the seal check and searches."""
    model = setup.model
    solver = SolverQuasiStatic(model, settings)
    apply_tissue(solver, setup.scene.tissue)
    therapy = None
    with count_device_work() as work:
        if setup.scene.therapy is None:
            state, report = solver.solve(model.state())
            forces, _ = solver.elastic_forces(state.positions)
        else:
            therapy = therapy_outcome(solver, model.state(), setup.scene.therapy)
            state, report, forces = therapy.fit.state, therapy.fit.report, therapy.fit.forces
    measures = compute_measures(model, state.positions, forces)[0]
    return FitResult(
        setup=setup,
        settings=settings,
        report=report,
        deformed=state.positions.numpy()[0],
        forces=forces.numpy()[0],
        measures=measures,
        therapy=therapy,
        contact=solver.contact.as_solved(0),
        device_work=work,
    )


def write_fit(
    result: FitResult, out: Path, *, dump: bool = False, extra: dict | None = None, records: dict | None = None
) -> dict:
    """Write ``fit.json``, ``deformed.ply`` and, with ``dump``, ``fit.npz`` into ``out``;
    ``records``: {kind: path} of the Rerun and USD records written for the fit."""
    out = Path(out)
    setup = result.setup
    model = setup.model
    topo = model.topology
    files = dict(records or {})
    files["deformed"] = str(
        write_deformed(out / "deformed.ply", result.deformed, topo.boundary_faces, result.measures.pressure)
    )
    if dump:
        if result.contact is None:
            raise ValueError("fit.npz needs the contact field as solved: a FitResult from fit() has it")
        load = None if result.therapy is None else result.therapy.fit.load

        def write_npz(tmp: Path):
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    rest=model.rest_numpy(0) if result.therapy is None else result.therapy.fit.rest.numpy()[0],
                    deformed=result.deformed,
                    tets=topo.tets.astype(np.int32),
                    fixed=topo.fixed.astype(bool),
                    face_vertices=setup.face.vertices.astype(np.float64),
                    face_triangles=setup.face.triangles.astype(np.int32),
                    young=np.float64(model.material.young),
                    poisson=np.float64(model.material.poisson),
                    material_model=np.str_(model.material.model.value),
                    contact_weight=np.float64(result.settings.contact_weight),
                    **result.contact,
                    load=np.zeros_like(result.forces) if load is None else load[0],
                    surface_grid=topo.surface_grid.astype(np.int32),
                    forces=result.forces,
                )

        files["dump"] = str(atomic_write(out / "fit.npz", write_npz))
    summary = {
        "scene": setup.scene.name,
        "device": str(model.device),
        "units": {"length": "mm", "force": "N", "pressure": "MPa", "energy": "N mm"},
        "cushion": setup.design.name,
        "face": setup.face.name,
        "face_scale_to_mm": setup.face.scale,  # found from the scan's size unless the scene gave it
        "face_unit_note": setup.face.unit_note,
        "face_rotation": None if setup.face.rotation is None else setup.face.rotation.tolist(),
        "face_orientation_note": setup.face.orientation_note,
        "face_landmark_note": setup.face.landmark_note,
        "face_surface_note": setup.face.surface_note,
        "tets": int(model.tet_count),
        "nodes": int(model.node_count),
        "material": {
            "young_MPa": model.material.young,
            "poisson": model.material.poisson,
            "model": model.material.model.value,
        },
        "solver": {
            "mode": result.settings.mode.value,
            "contact_weight_N_per_mm": result.settings.contact_weight,
            "tolerance": result.settings.tolerance,
            "grid_spacing_mm": result.settings.grid_spacing,
        },
        "solve": result.report.to_mapping(0),
        "device_work": None if result.device_work is None else result.device_work.to_mapping(),
        "measures": result.measures.to_mapping(),
        "files": files,
    }
    if result.therapy is not None:
        summary["therapy"] = result.therapy.to_mapping(setup.scene.therapy)
    if setup.scene.tissue is not None:
        summary["tissue"] = setup.scene.tissue.to_mapping()
    if extra:
        summary.update(extra)
    atomic_write(out / "fit.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))
    return summary
