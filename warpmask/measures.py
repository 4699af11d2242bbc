"""Leakage and comfort of a fitted cushion (paper Sec. 4.2, Eq. 10-13).

See :mod:`warpmask.kernels.measures` for the definitions.  Areas are taken on the deformed
contact surface (the paper's code does the same).  Forces are the elastic nodal forces
f = -dU/dx at equilibrium, which balance the contact forces there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels import measures as measure_kernels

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
        }


def compute_measures(model, positions: wp.array, forces: wp.array, *, leak_weight: float = DEFAULT_LEAK_WEIGHT, sharpness: float = DEFAULT_SHARPNESS) -> list[Measures]:
    """Measures of every design from deformed positions and elastic forces ((D, N) vec3d)."""
    topo = model.topology
    if topo is None:
        raise ValueError("measures need a swept cushion model (its contact surface grid)")
    dev = model.device
    d, n = model.design_count, model.node_count
    n_t, n_u = topo.surface_grid.shape
    area = wp.zeros((d, n), dtype=wp.float64, device=dev)
    tris = wp.array(topo.contact_faces, dtype=wp.int32, device=dev)
    wp.launch(measure_kernels.vertex_area_kernel, dim=(d, tris.shape[0]), inputs=[tris, positions], outputs=[area], device=dev)
    grid = wp.array(topo.surface_grid, dtype=wp.int32, device=dev)
    fsum = wp.zeros((d, n_t), dtype=wp.float64, device=dev)
    asum = wp.zeros((d, n_t), dtype=wp.float64, device=dev)
    pressure = wp.zeros((d, n), dtype=wp.float64, device=dev)
    wp.launch(
        measure_kernels.profile_sums_kernel,
        dim=(d, n_t, n_u),
        inputs=[grid, wp.float64(sharpness), forces, area],
        outputs=[fsum, asum, pressure],
        device=dev,
    )
    outs = [wp.zeros(d, dtype=wp.float64, device=dev) for _ in range(4)]
    wp.launch(measure_kernels.leakage_comfort_kernel, dim=d, inputs=[wp.float64(leak_weight), fsum, asum], outputs=outs, device=dev)
    vf, va, leak, comf = (o.numpy() for o in outs)
    fs, as_, pr, f = fsum.numpy(), asum.numpy(), pressure.numpy(), forces.numpy()
    surface = topo.surface_grid[:, 1:].ravel()
    result = []
    for k in range(d):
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
            )
        )
    return result
