"""Placement and size before shape: the cushion a design starts from.

For each size of the scene's template (:class:`~warpmask.geometry.templates.CushionSize`; a
cushion that is not a template keeps its own) the cushion is placed from the landmarks and
scored as placed; the best size's rigid placement is then optimised
(:mod:`warpmask.design.rigid_placement`).  Every size is scored on one scale: the measures
normalised by the scene's own size as placed, and the frame force held at that cushion's, so
that a size wins by spreading the same force, not by pressing less (where the seal objective
weighs the strap force a seal needs, that force is a term of the objective and is not held).
Units: mm, rad, N.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from warpmask.commands.placement import PLACEMENT_ERRORS, SceneSetup, resized, with_design
from warpmask.design.map import DesignError, GradientMethod
from warpmask.design.rigid_placement import PlacedCushion, PlacementSettings, RigidPlacement, optimise_placement
from warpmask.design.settings import DesignSettings
from warpmask.geometry.templates import face_frame


@dataclass(kw_only=True)
class PlacementChoice:
    """The chosen size and placement, and the search's row for every size tried."""

    size: str  # the chosen size ("as given" for a cushion that is not a template)
    translation: np.ndarray  # (3,) (lateral, up, n) [mm]
    tilt: np.ndarray  # (3,) about (lateral, up, n) [rad]
    rows: list = field(default_factory=list)  # one per size: its start and end
    seconds: float = 0.0

    def to_mapping(self) -> dict:
        return {
            "size": self.size,
            "translation_mm": self.translation.tolist(),
            "tilt_rad": self.tilt.tolist(),
            "candidates": self.rows,
            "seconds": self.seconds,
        }


def _summary(evaluation) -> dict:
    """Objective, measures, frame force and peak pressure of a placement search's evaluation."""
    t, m = evaluation.terms[0], evaluation.measures[0]
    return {
        "objective": float(evaluation.objective),
        "E_leak": t["E_leak"],
        "E_comf": t["E_comf"],
        "total_force_N": t["total_force_N"],
        "frame_force_N": t.get("frame_force_N"),
        "peak_pressure_MPa": float(m.pressure.max()),
    }


def placement_for(scene, place: bool | None) -> PlacementSettings | None:
    """The placement search a design of ``scene`` runs: the scene's ``[placement]`` (on by
    default) unless ``place`` (a ``--place`` / ``--no-place`` flag) says otherwise; None: off."""
    if place is None:
        return scene.placement
    return (scene.placement or PlacementSettings()) if place else None


def search_settings(design: DesignSettings, placement: PlacementSettings) -> DesignSettings:
    """The design settings of the placement's maps: the design's objective, the trajectory free
    and its connector-edge term off, on the adjoint path; the frame force held where the
    objective does not weigh the strap force itself (the seal objective's ``strap_weight``).  A
    seal objective without that term (the clinical scene's: seal and comfort at the patient's
    strap force) holds it too, or a size would seal by pressing harder at the placed frame and
    then need more strap force than the others."""
    weighs_strap = design.weights.strap > 0.0
    return replace(
        design,
        gradient=GradientMethod.ADJOINT,
        free_trajectory=True,
        weights=replace(
            design.weights, hold_force=0.0 if weighs_strap else placement.hold_force_weight, normalise=True
        ),
        constraints=replace(design.constraints, boundary_weight=0.0),
    )


def choose_placement(
    setup: SceneSetup,
    design: DesignSettings,
    placement: PlacementSettings,
    start,
    *,
    at_strap=None,
    on_stage=None,
) -> tuple[SceneSetup, PlacementChoice]:
    """The scene set up with the chosen size and placement, and the choice.

    ``start(setup, settings, **kw)`` builds the design's map on a set-up (its pressure, tissue and
    expression inputs) and returns it with the set-up it started on: the scene's own size first,
    whose start may be placed again through the face model (a failed start,
    :func:`warpmask.commands.design.run_design`); the other sizes are placed through the landmarks
    that start used (:func:`~warpmask.commands.placement.resized`), not read again.

    ``at_strap(setup)`` (a force-controlled scene's): the set-up with its frame where the strap
    force balances its cushion.  Each size is then scored there, all at the patient's strap force
    (a larger cushion's larger connector takes more of it for the air, so one frame force for
    all would favour it), with no held force; the best one's rigid placement then holds its own
    frame force.  ``on_stage(text)`` hears of each size.
    """
    began = time.perf_counter()
    scene = setup.scene
    if setup.model.design_count != 1:
        raise DesignError(f"{scene.source}: [placement] places one cushion on one face; the scene has expressions")
    template = scene.cushion.source.template is not None
    own = scene.alignment.size
    sizes = [own, *(s for s in placement.sizes if s != own)] if template else [own]
    settings = search_settings(design, placement)
    # At one strap force the sizes need no held frame force to be compared fairly.
    scoring = settings if at_strap is None else replace(settings, weights=replace(settings.weights, hold_force=0.0))
    frame = face_frame(scene.alignment)
    # Every size is scored as placed (one equilibrium each); the rigid placement of the best is then optimised.
    reference, best, rows, placed_on = None, None, [], setup
    for size in sizes:
        label = size.value if template else "as given"
        if on_stage:
            on_stage(f"placement: the {label} size as placed")
        try:
            candidate = placed_on if size == own else resized(placed_on, size)
            if at_strap is not None:
                candidate = at_strap(candidate)
            design_map, candidate = start(candidate, scoring, reference=reference)
        except (DesignError, *PLACEMENT_ERRORS) as error:
            rows.append({"size": label, "error": str(error)})
            continue
        if size == own:
            placed_on = candidate  # where the landmarks that start came through are kept
        reference = design_map.reference
        as_placed = design_map.evaluate(design_map.z0)
        rows.append({"size": label, "start": _summary(as_placed)})
        if best is None or as_placed.objective < best[2]:
            best = (candidate, design_map, as_placed.objective, rows[-1])
    if best is None:
        raise DesignError(f"{scene.source}: no size of the cushion could be placed: {rows[0]['error']}")
    candidate, design_map, _, row = best
    if at_strap is not None and settings.weights.hold_force > 0.0:
        # The rigid placement holds the chosen size's own frame force at the strap (normalised
        # by its own start, as its shape's design will be).
        design_map, candidate = start(candidate, settings)
    if on_stage:
        on_stage(f"placement: moving the {row['size']} size")
    rigid = RigidPlacement(candidate.design.control_points, frame)
    placed: PlacedCushion = optimise_placement(design_map, rigid, placement)
    row.update(
        end=_summary(placed.end),
        translation_mm=placed.translation.tolist(),
        tilt_rad=placed.tilt.tolist(),
        steps=placed.steps,
        stop=placed.stop,
    )
    choice = PlacementChoice(
        size=row["size"],
        translation=placed.translation,
        tilt=placed.tilt,
        rows=rows,
        seconds=time.perf_counter() - began,
    )
    return with_design(candidate, placed.design), choice
