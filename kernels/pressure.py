"""Warp kernels of the therapy pressure: the air inside the mask pushing on the cushion.

The CPAP pressure p [MPa] acts on the cushion's air-side surface.  A triangle (a, b, c) of that
surface, oriented outward of the cushion (into the air), carries the force -p A n = -p/2
(b - a) x (c - a) [N], a third on each of its nodes (exact for a uniform pressure on a flat
triangle).  The nodal forces are a dead load of potential -f . (x - X) [N mm], so the solve's
energy, Newton steps and line search stay those of a conservative problem.
"""

import warp as wp

SIXTH = wp.constant(wp.float64(1.0 / 6.0))


@wp.kernel
def pressure_load_kernel(
    # Model:
    triangles: wp.array2d(dtype=wp.int32),
    pressure: wp.array(dtype=wp.float64),
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    load_out: wp.array2d(dtype=wp.vec3d),
):
    """Add the pressure force of triangle t of design d (``pressure[d]`` [MPa] on the triangles
    at positions ``x`` [mm]) to its three nodes [N] (``load_out`` zeroed by the caller)."""
    d, t = wp.tid()
    i = triangles[t, 0]
    j = triangles[t, 1]
    k = triangles[t, 2]
    f = (-pressure[d] * SIXTH) * wp.cross(x[d, j] - x[d, i], x[d, k] - x[d, i])
    wp.atomic_add(load_out, d, i, f)
    wp.atomic_add(load_out, d, j, f)
    wp.atomic_add(load_out, d, k, f)


@wp.kernel
def external_load_kernel(
    # Model:
    load: wp.array2d(dtype=wp.vec3d),
    rest: wp.array2d(dtype=wp.vec3d),
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    elastic_force: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    force_out: wp.array2d(dtype=wp.vec3d),
    energy_out: wp.array(dtype=wp.float64),
):
    """force_out = elastic force + load [N]; the load's potential -load . (x - X) [N mm] is added
    to the energy of each design."""
    d, i = wp.tid()
    force_out[d, i] = elastic_force[d, i] + load[d, i]
    wp.atomic_sub(energy_out, d, wp.dot(load[d, i], x[d, i] - rest[d, i]))
