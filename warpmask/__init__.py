"""warpmask: differentiable simulation kernels (NVIDIA Warp) that design custom-fit CPAP mask cushions.

Units everywhere: millimetres [mm], newtons [N], megapascals [MPa = N/mm^2].

The public API, by stage of the pipeline (each name lives in one module of the package named
beside it; ``docs/architecture.md`` draws the whole)::

    io        load_scene, Scene, export_cushion, load_design
    face      FaceMesh, FaceQuery, load_face, face_from_arrays, Landmarks, detect_landmarks,
              make_headform, HeadformSize
    geometry  CushionDesign, ProfileParam, ShellResolution, SweptSurface, TemplateKind, Alignment,
              place_template
    sim       Material, MaterialModel, ModelBuilder, Model, State, SolverQuasiStatic,
              SolverSettings, SolveMode, SolveReport, SolveStatus, Contact, ContactBlock,
              Measures, compute_measures
    therapy   TherapySettings, TissueSettings
    design    DesignMap, DesignSettings, GradientMethod, ObjectiveWeights, ConstraintSettings,
              OptimiserSettings, minimise
    records   Recorder, RecordFrame, RecordScene, open_recorders
    mould     MouldSettings, build_mould
    commands  setup_scene, SceneSetup, fit, FitResult, write_fit, run_design, DesignResult,
              write_design, compare_scene, run_batch, BatchSettings

A fit and a design in a few lines::

    import warpmask as wm

    setup = wm.setup_scene(wm.load_scene("default"), device="cpu")     # face, landmarks, cushion, model
    solver = wm.SolverQuasiStatic(setup.model, wm.SolverSettings())
    state, report = solver.solve(setup.model.state())                 # the equilibrium (Eq. 7)

The names are imported on first use, so ``import warpmask`` loads neither Warp nor the optional
packages (Rerun, USD, matplotlib, Ray, manifold3d).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_HOMES = {
    "warpmask.io.scene": ("load_scene", "Scene"),
    "warpmask.io.export": ("export_cushion",),
    "warpmask.io.design_file": ("load_design",),
    "warpmask.face.mesh": ("FaceMesh", "load_face", "face_from_arrays"),
    "warpmask.face.distance": ("FaceQuery",),
    "warpmask.face.landmarks": ("Landmarks", "detect_landmarks"),
    "warpmask.face.headform": ("make_headform", "HeadformSize"),
    "warpmask.geometry.cushion": ("CushionDesign", "ProfileParam"),
    "warpmask.geometry.sweep": ("ShellResolution", "SweptSurface"),
    "warpmask.geometry.templates": ("TemplateKind", "Alignment", "place_template"),
    "warpmask.sim.material": ("Material", "MaterialModel"),
    "warpmask.sim.model": ("ModelBuilder", "Model", "State"),
    "warpmask.sim.solver": ("SolverQuasiStatic", "SolverSettings", "SolveMode", "SolveReport", "SolveStatus"),
    "warpmask.sim.contact": ("Contact", "ContactBlock"),
    "warpmask.sim.measures": ("Measures", "compute_measures"),
    "warpmask.therapy.settings": ("TherapySettings",),
    "warpmask.therapy.tissue": ("TissueSettings",),
    "warpmask.design.map": ("DesignMap", "GradientMethod"),
    "warpmask.design.settings": ("DesignSettings",),
    "warpmask.design.weights": ("ObjectiveWeights", "ConstraintSettings"),
    "warpmask.design.optimizer": ("OptimiserSettings", "minimise"),
    "warpmask.records.frame": ("Recorder", "RecordFrame", "RecordScene"),
    "warpmask.records.recorders": ("open_recorders",),
    "warpmask.mould.model": ("MouldSettings",),
    "warpmask.mould.build": ("build_mould",),
    "warpmask.commands.placement": ("setup_scene", "SceneSetup"),
    "warpmask.commands.fit": ("fit", "FitResult", "write_fit"),
    "warpmask.commands.design": ("run_design", "DesignResult", "write_design"),
    "warpmask.commands.compare": ("compare_scene",),
    "warpmask.commands.batch": ("run_batch", "BatchSettings"),
}
_MODULE_OF = {name: module for module, names in _HOMES.items() for name in names}

__all__ = ["__version__", *sorted(_MODULE_OF)]


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'warpmask' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
