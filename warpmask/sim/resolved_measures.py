"""Measures of a fitted cushion that converge as its shell is refined (reporting, not design).

The paper's measures (:mod:`warpmask.kernels.measures`) sum squared *nodal* forces, so they move
with the node count by construction: halving the spacing along u and t quarters every nodal force
and, at the same contact, divides F_j = sum_i |f_ij|^2 by about 8 and E_comf by about 4.  The ones
here are integrals of the contact pressure along each profile, taken per unit length of the
trajectory, so a finer shell approximates the same continuum quantity instead of a smaller one.

On the contact surface (profile rows j = 0..n_t-1, periodic; columns i = 1..n_u-1, the connector
column left out as in the paper's measures), with x the deformed positions [mm], f the elastic
nodal forces [N] and A one third of the deformed 1-ring area [mm^2]:

* p_ij = |f_ij| / A_ij the contact pressure [MPa];
* w_ij = |x_{j+1,i} - x_{j-1,i}| / 2 the strip width along the trajectory at the node [mm], so
  that A_ij / w_ij is the node's share of the profile's length;
* c_ij = tanh((p_ij / SEAL_PRESSURE)^2) the contact indicator: a pressure [MPa] instead of the
  paper's squared nodal force (which falls with refinement), so that a node counts as touching
  once it presses about as hard as the therapy pressure it must hold;
* per profile, the line load Q_j = sum_i |f_ij| / w_ij [N/mm] and the contact width
  C_j = sum_i c_ij A_ij / w_ij [mm];
* ``line_load_variance`` var_j Q_j [N^2/mm^2] and ``contact_width_variance`` var_j C_j [mm^2]
  (population variances): the analogues of the paper's V_force and V_contact;
* ``seal_variation`` = var_j Q_j / mean_j(Q)^2 + var_j C_j / mean_j(C)^2 [-], the squared
  coefficients of variation: 0 for a seal of the same line load and width all round, and
  unchanged by a uniform change of the strap force (the paper's E_leak falls with it);
* ``contact_area`` = sum c A [mm^2] and ``rms_pressure`` = sqrt(sum p^2 c A / sum c A) [MPa], the
  root-mean-square pressure over the area in contact: the analogue of E_comf.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SEAL_PRESSURE = 20.0 * 98.0665e-6  # [MPa] 20 cmH2O, the therapy pressure the scenes seal


@dataclass(kw_only=True, frozen=True)
class ResolvedMeasures:
    """The refinement-converging measures of one design (see the module's docstring)."""

    line_load: np.ndarray  # (n_t,) Q_j [N/mm]
    contact_width: np.ndarray  # (n_t,) C_j [mm]
    line_load_variance: float  # [N^2/mm^2]
    contact_width_variance: float  # [mm^2]
    seal_variation: float | None  # [-]; None when nothing touches
    contact_area: float  # [mm^2]
    rms_pressure: float | None  # [MPa]; None when nothing touches

    def to_mapping(self) -> dict:
        return {
            "seal_variation": self.seal_variation,
            "rms_pressure_MPa": self.rms_pressure,
            "contact_area_mm2": self.contact_area,
            "line_load_variance_N2_per_mm2": self.line_load_variance,
            "contact_width_variance_mm2": self.contact_width_variance,
            "line_load_along_trajectory_N_per_mm": self.line_load.tolist(),
            "contact_width_along_trajectory_mm": self.contact_width.tolist(),
        }


def resolved_measures(
    surface_grid: np.ndarray, positions: np.ndarray, forces: np.ndarray, area: np.ndarray
) -> ResolvedMeasures:
    """The measures of one design from its contact surface's node ids ((n_t, n_u) int), deformed
    positions ((N, 3) [mm]), elastic nodal forces ((N, 3) [N]) and 1-ring areas / 3 ((N,) [mm^2])."""
    nodes = np.asarray(surface_grid)[:, 1:]
    x = np.asarray(positions, dtype=np.float64)
    f = np.linalg.norm(np.asarray(forces, dtype=np.float64)[nodes], axis=-1)
    a = np.asarray(area, dtype=np.float64)[nodes]
    width = 0.5 * np.linalg.norm(x[np.roll(nodes, -1, axis=0)] - x[np.roll(nodes, 1, axis=0)], axis=-1)
    pressure = np.divide(f, a, out=np.zeros_like(f), where=a > 0.0)
    touching = np.tanh((pressure / SEAL_PRESSURE) ** 2)
    line_load = (f / width).sum(axis=1)
    contact_width = (touching * a / width).sum(axis=1)
    contact_area = float((touching * a).sum())
    in_contact = contact_area > 0.0 and line_load.mean() > 0.0
    return ResolvedMeasures(
        line_load=line_load,
        contact_width=contact_width,
        line_load_variance=float(line_load.var()),
        contact_width_variance=float(contact_width.var()),
        seal_variation=(
            float(line_load.var() / line_load.mean() ** 2 + contact_width.var() / contact_width.mean() ** 2)
            if in_contact
            else None
        ),
        contact_area=contact_area,
        rms_pressure=float(np.sqrt((pressure**2 * touching * a).sum() / contact_area)) if in_contact else None,
    )
