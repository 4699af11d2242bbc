"""Warp kernels of the swept-surface cushion (paper Eq. 1-6), batched over designs.

Every array has a leading design axis ``d``; all designs of a batch share one sampling (the basis
tables).  Everything is float64, the precision of the fit: the rest shell is then the same on
every device to round-off, and finite differences of the whole design map resolve its gradient.  Lengths are in
millimetres, angles in radians.  Profile parameters per key profile or
per sample, in this order (see :class:`warpmask.geometry.cushion.ProfileParam`)::

    0 b0_x, 1 b0_y        joint b0 of the two Bezier halves (the contact ridge) [mm]
    2 theta               angle of the joint tangent t = (cos, sin), flap -> wall [rad]
    3 wall_length         |b1_wall - b0|, b1_wall = b0 + l_wall t [mm]
    4 flap_length         |b1_flap - b0|, b1_flap = b0 - l_flap t [mm]
    5 wall_end_x, 6 _y    b2 of the wall half, on the connector (fixed edge, u = 0) [mm]
    7 flap_end_x, 8 _y    b2 of the flap half, the free inner edge (u = 1) [mm]

Profile coordinates: x along the frame's r1 = n x r3 (outward, away from the mask opening),
y along the coronal normal n (away from the face, toward the connector).
"""

import warp as wp

PROFILE_PARAM_COUNT = 9
HALF = wp.constant(wp.float64(0.5))
ONE = wp.constant(wp.float64(1.0))
TWO = wp.constant(wp.float64(2.0))


@wp.func
def profile_eval(prm: wp.array3d(dtype=wp.float64), d: int, j: int, u: wp.float64):
    """Profile point p(u) and dp/du of sample ``j`` of design ``d`` (Eq. 4-5), u in [0, 1]."""
    b0 = wp.vec2d(prm[d, j, 0], prm[d, j, 1])
    tangent = wp.vec2d(wp.cos(prm[d, j, 2]), wp.sin(prm[d, j, 2]))
    p = wp.vec2d()
    dp = wp.vec2d()
    if u <= HALF:
        # Wall half: Bezier(wall_end, b0 + l_wall t, b0) at s = 2u.
        s = TWO * u
        c0 = wp.vec2d(prm[d, j, 5], prm[d, j, 6])
        c1 = b0 + prm[d, j, 3] * tangent
        p = (ONE - s) * (ONE - s) * c0 + TWO * s * (ONE - s) * c1 + s * s * b0
        dp = TWO * (TWO * (ONE - s) * (c1 - c0) + TWO * s * (b0 - c1))
    else:
        # Flap half: Bezier(b0, b0 - l_flap t, flap_end) at s = 2u - 1.
        s = TWO * u - ONE
        c1 = b0 - prm[d, j, 4] * tangent
        c2 = wp.vec2d(prm[d, j, 7], prm[d, j, 8])
        p = (ONE - s) * (ONE - s) * b0 + TWO * s * (ONE - s) * c1 + s * s * c2
        dp = TWO * (TWO * (ONE - s) * (c1 - b0) + TWO * s * (c2 - c1))
    return p, dp


@wp.kernel
def trajectory_kernel(
    # Inputs:
    control_points: wp.array2d(dtype=wp.vec3d),
    basis_index: wp.array2d(dtype=wp.int32),
    basis_value: wp.array2d(dtype=wp.float64),
    basis_derivative: wp.array2d(dtype=wp.float64),
    normal: wp.vec3d,
    # Outputs:
    position_out: wp.array2d(dtype=wp.vec3d),
    tangent_out: wp.array2d(dtype=wp.vec3d),
):
    """q(t_j) (Eq. 2) and the unit tangent projected on the coronal plane, P_n q'(t_j) (Eq. 3)."""
    d, j = wp.tid()
    q = wp.vec3d()
    dq = wp.vec3d()
    for a in range(4):
        c = control_points[d, basis_index[j, a]]
        q += basis_value[j, a] * c
        dq += basis_derivative[j, a] * c
    dq = dq - wp.dot(dq, normal) * normal
    position_out[d, j] = q
    tangent_out[d, j] = wp.normalize(dq)


@wp.kernel
def relax_tangents_kernel(
    # Inputs:
    tangent_in: wp.array2d(dtype=wp.vec3d),
    sweep: int,
    sweep_count: wp.array(dtype=wp.int32),
    # Outputs:
    tangent_out: wp.array2d(dtype=wp.vec3d),
):
    """One frame-relaxation sweep: t_j <- normalize(t_{j-1} + 2 t_j + t_{j+1}) (periodic in j).

    Designs whose own sweep count is reached copy their tangents unchanged.
    """
    d, j = wp.tid()
    n = tangent_in.shape[1]
    if sweep < sweep_count[d]:
        t = tangent_in[d, (j + n - 1) % n] + TWO * tangent_in[d, j] + tangent_in[d, (j + 1) % n]
        tangent_out[d, j] = wp.normalize(t)
    else:
        tangent_out[d, j] = tangent_in[d, j]


@wp.kernel
def interpolate_profiles_kernel(
    # Inputs:
    key_profiles: wp.array3d(dtype=wp.float64),
    weights: wp.array2d(dtype=wp.float64),
    # Outputs:
    sample_profiles_out: wp.array3d(dtype=wp.float64),
):
    """Profile parameters at sample j: the periodic cubic spline through the key profiles."""
    d, j, c = wp.tid()
    acc = wp.float64(0.0)
    for k in range(key_profiles.shape[1]):
        acc += weights[j, k] * key_profiles[d, k, c]
    sample_profiles_out[d, j, c] = acc


@wp.kernel
def shell_nodes_kernel(
    # Inputs:
    position: wp.array2d(dtype=wp.vec3d),
    tangent: wp.array2d(dtype=wp.vec3d),
    sample_profiles: wp.array3d(dtype=wp.float64),
    u_values: wp.array(dtype=wp.float64),
    h_values: wp.array(dtype=wp.float64),
    normal: wp.vec3d,
    # Outputs:
    nodes_out: wp.array2d(dtype=wp.vec3d),
    surface_normal_out: wp.array2d(dtype=wp.vec3d),
):
    """Shell node x_ijk = q(t_j) + R(t_j) (p(u_i) - h_k n_p(u_i)) (Eq. 6); node = (k n_t + j) n_u + i.

    n_p is the unit profile normal, dp/du turned by +90 degrees, which points toward the face at
    the joint; ``surface_normal_out`` holds it in 3-D (the cushion surface normal).
    """
    d, node = wp.tid()
    n_u = u_values.shape[0]
    n_t = position.shape[1]
    i = node % n_u
    j = (node / n_u) % n_t
    k = node / (n_u * n_t)
    p, dp = profile_eval(sample_profiles, d, j, u_values[i])
    n2 = wp.normalize(wp.vec2d(-dp[1], dp[0]))
    r3 = tangent[d, j]
    r1 = wp.cross(normal, r3)
    h = h_values[k]
    nodes_out[d, node] = position[d, j] + (p[0] - h * n2[0]) * r1 + (p[1] - h * n2[1]) * normal
    surface_normal_out[d, node] = n2[0] * r1 + n2[1] * normal
