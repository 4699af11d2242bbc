"""Leakage and comfort of a fitted cushion (paper Sec. 4.2, Eq. 10-13).

See :mod:`warpmask.kernels.measures` for the definitions, and
:mod:`warpmask.sim.resolved_measures` for the measures reported beside them that converge as the
shell is refined (the paper's sum squared nodal forces, so they move with the node count).
Areas are taken on the deformed contact surface (the paper's code does the same).  Forces are the elastic nodal forces
f = -dU/dx at equilibrium, which balance the contact forces there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpmask.kernels import measures as measure_kernels
from warpmask.sim.read_back import read_back
from warpmask.sim.resolved_measures import ResolvedMeasures, resolved_measures

DEFAULT_LEAK_WEIGHT = 111.0  # lambda of Eq. 12
DEFAULT_SHARPNESS = 100.0  # k of s = tanh(k |f|^2) [1/N^2]
CONTACT_AREA_FLOOR = 1e-9  # [mm^2] below this total "area in contact", E_comf is undefined


@dataclass(kw_only=True)
class Measures:
    """Measures of one design (arrays along the trajectory have n_t entries)."""

    v_force: float  # [N^4]
    v_contact: float  # [mm^4]
    e_leak: float
    e_comf: float | None  # [MPa^2]; None when nothing touches
    force_sum: np.ndarray  # (n_t,) F_j [N^2]
    area_sum: np.ndarray  # (n_t,) S_j [mm^2]
    pressure: np.ndarray  # (N,) |f| / A [MPa] on the contact surface, 0 elsewhere
    total_force: float  # [N] magnitude of the summed contact-surface forces
    resolved: ResolvedMeasures  # the refinement-converging measures of the same equilibrium

    @property
    def in_contact(self) -> bool:
        return self.e_comf is not None

    def to_mapping(self) -> dict:
        return {
            "E_leak": self.e_leak,
            "E_comf": self.e_comf,
            "V_force": self.v_force,
            "V_contact": self.v_contact,
            "status": "contact" if self.in_contact else "no-contact",
            "total_force_N": self.total_force,
            "max_pressure_MPa": float(self.pressure.max()),
            "force_sum_along_trajectory_N2": self.force_sum.tolist(),
            "area_sum_along_trajectory_mm2": self.area_sum.tolist(),
            "resolved": self.resolved.to_mapping(),
        }


@dataclass
class MeasureArrays:
    """The measures of a batch on the device (no read-back; recordable on a ``wp.Tape``)."""

    area: wp.array  # (D, N) deformed 1-ring area / 3 [mm^2]
    force_sum: wp.array  # (D, n_t) F_j [N^2]
    area_sum: wp.array  # (D, n_t) S_j [mm^2]
    pressure: wp.array  # (D, N) [MPa]
    v_force: wp.array  # (D,) [N^4]
    v_contact: wp.array  # (D,) [mm^4]
    leak: wp.array  # (D,) E_leak
    comfort: wp.array  # (D,) E_comf [MPa^2], 0 where nothing touches


def measure_arrays(
    model,
    positions: wp.array,
    forces: wp.array,
    *,
    leak_weight: float = DEFAULT_LEAK_WEIGHT,
    sharpness: float = DEFAULT_SHARPNESS,
    requires_grad: bool = False,
) -> MeasureArrays:
    """Launch the measure kernels on deformed positions and elastic forces ((D, N) vec3d)."""
    topo = model.topology
    if topo is None:
        raise ValueError("measures need a swept cushion model (its contact surface grid)")
    dev = model.device
    d, n = model.design_count, model.node_count
    n_t, n_u = topo.surface_grid.shape
    kw = dict(dtype=wp.float64, device=dev, requires_grad=requires_grad)
    area = wp.zeros((d, n), **kw)
    tris = wp.array(topo.contact_faces, dtype=wp.int32, device=dev)
    wp.launch(
        measure_kernels.vertex_area_kernel, dim=(d, tris.shape[0]), inputs=[tris, positions], outputs=[area], device=dev
    )
    grid = wp.array(topo.surface_grid, dtype=wp.int32, device=dev)
    fsum, asum = wp.zeros((d, n_t), **kw), wp.zeros((d, n_t), **kw)
    pressure = wp.zeros((d, n), **kw)
    wp.launch(
        measure_kernels.profile_sums_kernel,
        dim=(d, n_t, n_u),
        inputs=[grid, wp.float64(sharpness), forces, area],
        outputs=[fsum, asum, pressure],
        device=dev,
    )
    moments = wp.zeros((d, 4), **kw)
    wp.launch(measure_kernels.profile_moments_kernel, dim=(d, n_t), inputs=[fsum, asum], outputs=[moments], device=dev)
    outs = [wp.zeros(d, **kw) for _ in range(4)]
    wp.launch(
        measure_kernels.leakage_comfort_kernel,
        dim=d,
        inputs=[wp.float64(leak_weight), n_t, moments],
        outputs=outs,
        device=dev,
    )
    return MeasureArrays(area, fsum, asum, pressure, *outs)


def compute_measures(
    model,
    positions: wp.array,
    forces: wp.array,
    *,
    leak_weight: float = DEFAULT_LEAK_WEIGHT,
    sharpness: float = DEFAULT_SHARPNESS,
) -> list[Measures]:
    """Measures of every design from deformed positions and elastic forces ((D, N) vec3d)."""
    arrays = measure_arrays(model, positions, forces, leak_weight=leak_weight, sharpness=sharpness)
    return host_measures(model, arrays, forces, positions)


def host_measures(model, arrays: MeasureArrays, forces: wp.array, positions: wp.array) -> list[Measures]:
    """Read the measures of every design back to the host (``forces`` and ``positions``: the
    (D, N) vec3d arrays they were computed from), with one read-back."""
    return measures_from_host(model, read_back(*measure_inputs(arrays, forces, positions)))


def measure_inputs(arrays: MeasureArrays, forces: wp.array, positions: wp.array) -> list[wp.array]:
    """The device arrays :func:`measures_from_host` needs, in its order (to read with others)."""
    a = arrays
    return [a.v_force, a.v_contact, a.leak, a.comfort, a.force_sum, a.area_sum, a.pressure, forces, positions, a.area]


def measures_from_host(model, host: list[np.ndarray]) -> list[Measures]:
    """The measures of every design from the host copies of :func:`measure_inputs`' arrays."""
    vf, va, leak, comf, fs, as_, pr, f, x, area = host
    grid = model.topology.surface_grid
    surface = grid[:, 1:].ravel()
    result = []
    for k in range(model.design_count):
        touching = as_[k].sum() > CONTACT_AREA_FLOOR
        result.append(
            Measures(
                v_force=float(vf[k]),
                v_contact=float(va[k]),
                e_leak=float(leak[k]),
                e_comf=float(comf[k]) if touching else None,
                force_sum=fs[k],
                area_sum=as_[k],
                pressure=pr[k],
                total_force=float(np.linalg.norm(f[k][surface].sum(axis=0))),
                resolved=resolved_measures(grid, x[k], f[k], area[k]),
            )
        )
    return result
