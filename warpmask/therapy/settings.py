"""Therapy conditions of a fit: the CPAP pressure on the cushion and the strap force on the frame.

The paper presses the mask a prescribed distance into the rigid face and leaves the air out.
Here a fit may also have

* the therapy pressure p (cmH2O in scenes and reports, 1 cmH2O = 98.0665 Pa; MPa inside), a
  pressure load on the cushion's air side (:meth:`SolverQuasiStatic.set_pressure`), computed on
  the rest shell (``PressureLoad.REST``, differentiable: the design uses it) or on the deformed
  one (``PressureLoad.FOLLOWER``, lagged: each solve takes the load of the last until the load
  changes by less than ``load_tolerance``);
* the strap force F [N] along the mask axis (``FrameControl.FORCE``): the frame, and with it the
  connector edge, slides along the axis until F balances what pushes the frame off the face, the
  cushion's reaction R (contact plus the pressure on the cushion) plus the pressure on the
  connector opening, F = R + p A_conn.  This is the strap force balancing the contact force plus
  the pressure on the mask's projected area, counted at the frame.

The settings live here (a scene holds them); the solve is :mod:`warpmask.therapy.fit`, the seal
check :mod:`warpmask.therapy.seal`.  Units: mm, N, MPa; the frame offset is positive toward the face
(the mask pressed deeper).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

CMH2O_MPA = 98.0665e-6
"""One cmH2O in MPa (N/mm^2)."""


class FrameControl(Enum):
    DISPLACEMENT = "displacement"  # the paper's: the frame stays where the scene places it
    FORCE = "force"  # the frame slides along the mask axis until the strap force balances


class SealCriterion(Enum):
    PRESSURE = "pressure"  # every profile's peak contact pressure above the air's, the sealed bands a closed ring
    LEAK = "leak"  # the air leaking through the gaps under the cushion at most leak_limit


class PressureLoad(Enum):
    REST = "rest"  # the pressure on the rest air side (a dead load; the design's gradient covers it)
    FOLLOWER = "follower"  # the pressure on the deformed air side, lagged one solve


@dataclass(kw_only=True, frozen=True)
class TherapySettings:
    """The therapy conditions of a fit (a scene's ``[therapy]`` table).

    ``pressure`` [cmH2O] acts on the air side; ``strap_force`` [N] (None: displacement control)
    holds the frame.  The frame moves at most ``max_offset`` mm from where the scene places it
    (at most the contact field's reach, 10 mm);
    the strap balance is solved to ``strap_tolerance`` of the strap force (relative: the
    contact problem may have more than one equilibrium near a frame position, and the solves
    warm-start from each other, so the reaction is only as smooth as that allows), or, where
    the reaction jumps across the strap force (a contact switching on or off as the frame moves),
    until the frame positions on the two sides of the jump are ``offset_tolerance`` mm apart:
    the frame sits at the jump, and the residual reported is the jump's.  The seal check's bisections search
    the pressure up to ``seal_pressure_max`` cmH2O and the strap force up to ``strap_force_max``
    N, each in ``bisections`` halvings; ``seal_target`` [cmH2O] is the pressure at which the least
    sealing strap force is reported.  ``compare_strap_force`` [N] is the strap force at which
    ``warpmask compare`` sets every cushion side by side (:mod:`warpmask.therapy.protocol`): 20 N,
    the low end of the strap forces with which the cushions of ``docs/results.md`` seal 20 cmH2O
    on a 0.05 MPa, 5 mm soft-tissue layer (19-33 N there), well inside the 60 N searched.
    ``seal_criterion`` says when a mask seals (:mod:`warpmask.therapy.seal`): by the contact
    pressure (``PRESSURE``, every profile's peak above the air pressure and the sealed bands a
    closed ring) or by the estimated leak (``LEAK``: the air through the gaps under the cushion at
    most ``leak_limit`` [L/min]; 24 L/min is the unintentional leak above which CPAP devices
    commonly report a large leak).
    """

    pressure: float = 0.0
    strap_force: float | None = None
    load: PressureLoad = PressureLoad.FOLLOWER
    strap_tolerance: float = 1e-3
    offset_tolerance: float = 1e-3
    load_tolerance: float = 1e-3
    max_offset: float = 6.0
    iterations: int = 40
    seal_pressure_max: float = 40.0
    strap_force_max: float = 60.0
    bisections: int = 8
    seal_target: float = 20.0
    compare_strap_force: float = 20.0
    seal_criterion: SealCriterion = SealCriterion.PRESSURE
    leak_limit: float = 24.0

    @property
    def control(self) -> FrameControl:
        return FrameControl.DISPLACEMENT if self.strap_force is None else FrameControl.FORCE

    def to_mapping(self) -> dict:
        return {
            "pressure_cmH2O": self.pressure,
            "strap_force_N": self.strap_force,
            "control": self.control.value,
            "load": self.load.value,
            "seal_target_cmH2O": self.seal_target,
            "compare_strap_force_N": self.compare_strap_force,
            "seal_criterion": self.seal_criterion.value,
            "leak_limit_L_per_min": self.leak_limit,
        }
