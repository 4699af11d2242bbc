"""Warp kernels of the design's shape terms: regularisation, penalties and barriers (paper Sec. 5.1).

Batched over designs (leading axis d).  Key profiles are (D, P, 9) arrays of the columns of
:class:`warpmask.geometry.cushion.ProfileParam` [mm, rad]; ``initial`` holds the design the optimisation
started from.  Every kernel adds its terms into ``terms_out`` (D, T) with atomics, each entry already
divided by its count (profiles, samples or tets) and multiplied by its weight; the columns, and the
weights ``weights`` (T,) by column, are those of the registered terms (:mod:`warpmask.design.terms`),
passed in as column indices.

Profile coordinates: x along r1 (outward), y along the coronal normal n (toward the connector).
Control points: wall b2 = wall end (on the connector), b1 = b0 + l_wall t; flap b1 = b0 - l_flap t,
b2 = flap end (free edge), t = (cos theta, sin theta).
"""

import warp as wp

# Columns of the role sums (D, ROLE_COUNT) that Eq. 14 combines (warpmask.design.terms.TermRole).
REGULARISER = 0  # the parts of E_regu
CONSTRAINT = 1  # penalties and barriers
GOAL = 2  # terms of their own
ROLE_COUNT = 3
OFFSET_SAMPLES = 16  # samples of each profile half at which the offset barrier is evaluated

ZERO = wp.constant(wp.float64(0.0))
ONE = wp.constant(wp.float64(1.0))
TWO = wp.constant(wp.float64(2.0))


@wp.func
def control_polygon(p: wp.array3d(dtype=wp.float64), d: int, k: int):
    """(wall end, wall b1, b0, flap b1, flap end) of key profile k [mm]."""
    b0 = wp.vec2d(p[d, k, 0], p[d, k, 1])
    t = wp.vec2d(wp.cos(p[d, k, 2]), wp.sin(p[d, k, 2]))
    return (
        wp.vec2d(p[d, k, 5], p[d, k, 6]),
        b0 + p[d, k, 3] * t,
        b0,
        b0 - p[d, k, 4] * t,
        wp.vec2d(p[d, k, 7], p[d, k, 8]),
    )


@wp.func
def polygon_length(p: wp.array3d(dtype=wp.float64), d: int, k: int):
    w2, w1, b0, f1, f2 = control_polygon(p, d, k)
    return wp.length(w1 - w2) + wp.length(b0 - w1) + wp.length(f1 - b0) + wp.length(f2 - f1)


@wp.func
def turn(a: wp.vec2d, b: wp.vec2d):
    """-det(a, b) / (|a| |b|): the sine of the turn from a to b, positive for a convex corner
    in profile coordinates (Eq. 15-16 up to the frame's handedness)."""
    return -(a[0] * b[1] - a[1] * b[0]) / (wp.length(a) * wp.length(b))


@wp.func
def corner_turns(p: wp.array3d(dtype=wp.float64), d: int, k: int):
    """(wall, flap) convexity of key profile k: Eq. 15 det(b0 - b1, b2 - b1) and Eq. 16
    det(b2 - b1, b0 - b1) of the paper, as the sine of the corner's turn."""
    w2, w1, b0, f1, f2 = control_polygon(p, d, k)
    return turn(b0 - w1, w2 - w1), turn(f2 - f1, b0 - f1)


@wp.func
def log_barrier(a: wp.float64, threshold: wp.float64):
    """-(a/a^ - 1)^2 log(a/a^) for 0 < a < a^ (the IPC barrier), 0 above a^; C2 at a^."""
    if a >= threshold:
        return ZERO
    r = a / threshold
    return -(r - ONE) * (r - ONE) * wp.log(r)


@wp.kernel
def key_profile_terms_kernel(
    # Model:
    initial: wp.array3d(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
    weights: wp.array(dtype=wp.float64),
    convex_margin: wp.float64,
    length: int,
    similarity: int,
    neighbour: int,
    convexity: int,
    # Inputs:
    profiles: wp.array3d(dtype=wp.float64),
    # Outputs:
    terms_out: wp.array2d(dtype=wp.float64),
    means_out: wp.array2d(dtype=wp.float64),
):
    """Per key profile k: the length, similarity, neighbour and convexity terms (into the columns
    ``length`` ... ``convexity``); and the sums of the ridge height and flap width changes over the
    profiles (``means_out`` (D, 2) [mm])."""
    d, k = wp.tid()
    count = profiles.shape[1]
    inv = ONE / wp.float64(count)
    nxt = (k + 1) % count
    l0 = polygon_length(initial, d, k)
    rel = (polygon_length(profiles, d, k) - l0) / l0
    wp.atomic_add(terms_out, d, length, weights[length] * inv * rel * rel)
    similarity_sum = ZERO
    neighbour_sum = ZERO
    for c in range(9):  # a constant range is unrolled, so the accumulations differentiate exactly
        a = (profiles[d, k, c] - initial[d, k, c]) / scale[c]
        b = (profiles[d, nxt, c] - profiles[d, k, c] - (initial[d, nxt, c] - initial[d, k, c])) / scale[c]
        similarity_sum += a * a
        neighbour_sum += b * b
    wp.atomic_add(terms_out, d, similarity, weights[similarity] * inv * similarity_sum)
    wp.atomic_add(terms_out, d, neighbour, weights[neighbour] * inv * neighbour_sum)
    wall, flap = corner_turns(profiles, d, k)
    shortfall = wp.max(convex_margin - wall, ZERO) * wp.max(convex_margin - wall, ZERO)
    shortfall += wp.max(convex_margin - flap, ZERO) * wp.max(convex_margin - flap, ZERO)
    wp.atomic_add(terms_out, d, convexity, weights[convexity] * inv * shortfall)
    wp.atomic_add(means_out, d, 0, inv * (profiles[d, k, 1] - initial[d, k, 1]))
    width = (profiles[d, k, 0] - profiles[d, k, 7]) - (initial[d, k, 0] - initial[d, k, 7])
    wp.atomic_add(means_out, d, 1, inv * width)


@wp.kernel
def mean_terms_kernel(
    # Model:
    weights: wp.array(dtype=wp.float64),
    size: int,
    width: int,
    # Inputs:
    means: wp.array2d(dtype=wp.float64),
    # Outputs:
    terms_out: wp.array2d(dtype=wp.float64),
):
    """The size and width terms (columns ``size``, ``width``): squares of the mean ridge height and
    flap width changes [1/mm^2]."""
    d = wp.tid()
    wp.atomic_add(terms_out, d, size, weights[size] * means[d, 0] * means[d, 0])
    wp.atomic_add(terms_out, d, width, weights[width] * means[d, 1] * means[d, 1])


@wp.func
def flap_steps(p: wp.array3d(dtype=wp.float64), d: int, j: int):
    """The two x decrements of the flap's control polygon [mm]: b0.x - b1.x and b1.x - b2.x.

    A quadratic Bezier's x is monotone exactly when both are of one sign, so both > 0 makes the
    flap a height field over the coronal plane (its profile plane contains n)."""
    b0x = p[d, j, 0]
    b1x = b0x - p[d, j, 4] * wp.cos(p[d, j, 2])
    return b0x - b1x, b1x - p[d, j, 7]


@wp.kernel
def height_field_kernel(
    # Model:
    weights: wp.array(dtype=wp.float64),
    column: int,
    threshold: wp.float64,
    # Inputs:
    sample_profiles: wp.array3d(dtype=wp.float64),
    # Outputs:
    terms_out: wp.array2d(dtype=wp.float64),
):
    """The height-field barrier (into ``column``) on the flap of every sampled profile j (threshold [mm])."""
    d, j = wp.tid()
    a, b = flap_steps(sample_profiles, d, j)
    inv = ONE / wp.float64(sample_profiles.shape[1])
    wp.atomic_add(terms_out, d, column, weights[column] * inv * (log_barrier(a, threshold) + log_barrier(b, threshold)))


@wp.func
def bezier_turning(p0: wp.vec2d, p1: wp.vec2d, p2: wp.vec2d, s: wp.float64):
    """Signed curvature [1/mm] of the quadratic Bezier (p0, p1, p2) at s (positive: turning left)."""
    d1 = TWO * ((ONE - s) * (p1 - p0) + s * (p2 - p1))
    d2 = TWO * (p2 - TWO * p1 + p0)
    speed = wp.length(d1)
    return (d1[0] * d2[1] - d1[1] * d2[0]) / (speed * speed * speed)


@wp.func
def offset_ratio(p: wp.array3d(dtype=wp.float64), d: int, j: int, q: int, thickness: wp.float64):
    """1 + tau kappa at sample q of profile j: the shell nodes sit at p - h n (n the left normal of
    the profile, 0 <= h <= tau), and that offset folds where 1 + tau kappa <= 0."""
    w2, w1, b0, f1, f2 = control_polygon(p, d, j)
    s = wp.float64(q % OFFSET_SAMPLES) / wp.float64(OFFSET_SAMPLES - 1)
    kappa = wp.float64(0.0)
    if q < OFFSET_SAMPLES:
        kappa = bezier_turning(w2, w1, b0, s)
    else:
        kappa = bezier_turning(b0, f1, f2, s)
    return ONE + thickness * kappa


@wp.kernel
def offset_barrier_kernel(
    # Model:
    weights: wp.array(dtype=wp.float64),
    column: int,
    threshold: wp.float64,
    thickness: wp.float64,
    # Inputs:
    sample_profiles: wp.array3d(dtype=wp.float64),
    # Outputs:
    terms_out: wp.array2d(dtype=wp.float64),
    ratio_out: wp.array3d(dtype=wp.float64),
):
    """The barrier (into ``column``) on 1 + tau kappa along both halves of every sampled profile
    (written to ``ratio_out`` (D, n_t, 2 OFFSET_SAMPLES) for the margins)."""
    d, j, q = wp.tid()
    r = offset_ratio(sample_profiles, d, j, q, thickness)
    ratio_out[d, j, q] = r
    inv = ONE / wp.float64(sample_profiles.shape[1] * 2 * OFFSET_SAMPLES)
    wp.atomic_add(terms_out, d, column, weights[column] * inv * log_barrier(r, threshold))


@wp.kernel
def volume_barrier_kernel(
    # Model:
    weights: wp.array(dtype=wp.float64),
    column: int,
    threshold: wp.float64,
    sign: wp.float64,
    initial_volume: wp.array2d(dtype=wp.float64),
    # Inputs:
    volume: wp.array2d(dtype=wp.float64),
    # Outputs:
    terms_out: wp.array2d(dtype=wp.float64),
):
    """The barrier (into ``column``) on every tet's rest volume (times ``sign``, the mesh's
    orientation) relative to its initial volume (threshold: a ratio)."""
    d, e = wp.tid()
    inv = ONE / wp.float64(volume.shape[1])
    ratio = sign * volume[d, e] / initial_volume[d, e]
    wp.atomic_add(terms_out, d, column, weights[column] * inv * log_barrier(ratio, threshold))


@wp.kernel
def closest_segment_kernel(
    # Model:
    edge_nodes: wp.array(dtype=wp.int32),
    curve: wp.array2d(dtype=wp.vec3d),
    # Inputs:
    rest: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    segment_out: wp.array2d(dtype=wp.int32),
):
    """The segment of the connector curve (a closed polyline, (D, C) points) closest to each
    connector-edge node (a choice, not differentiated)."""
    d, i = wp.tid()
    x = rest[d, edge_nodes[i]]
    count = curve.shape[1]
    best = wp.float64(1.0e30)
    index = int(0)
    for c in range(count):
        a = curve[d, c]
        seg = curve[d, (c + 1) % count] - a
        s = wp.clamp(wp.dot(x - a, seg) / wp.dot(seg, seg), ZERO, ONE)
        r = x - (a + s * seg)
        if wp.dot(r, r) < best:
            best = wp.dot(r, r)
            index = c
    segment_out[d, i] = index


@wp.kernel
def boundary_penalty_kernel(
    # Model:
    weights: wp.array(dtype=wp.float64),
    column: int,
    edge_nodes: wp.array(dtype=wp.int32),
    curve: wp.array2d(dtype=wp.vec3d),
    segment: wp.array2d(dtype=wp.int32),
    # Inputs:
    rest: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    terms_out: wp.array2d(dtype=wp.float64),
    distance_out: wp.array2d(dtype=wp.float64),
):
    """Squared distance [mm^2] of each connector-edge node to its closest curve segment (written
    to ``distance_out``, a length's adjoint being undefined at 0) and its penalty (into ``column``):
    Eq. 17 as a penalty, for designs whose trajectory moves."""
    d, i = wp.tid()
    x = rest[d, edge_nodes[i]]
    c = segment[d, i]
    a = curve[d, c]
    seg = curve[d, (c + 1) % curve.shape[1]] - a
    s = wp.clamp(wp.dot(x - a, seg) / wp.dot(seg, seg), ZERO, ONE)
    r = x - (a + s * seg)
    distance_out[d, i] = wp.dot(r, r)
    wp.atomic_add(terms_out, d, column, weights[column] * wp.dot(r, r) / wp.float64(edge_nodes.shape[0]))


@wp.kernel
def role_sum_kernel(
    # Model:
    role: wp.array(dtype=wp.int32),
    # Inputs:
    terms: wp.array2d(dtype=wp.float64),
    # Outputs:
    sums_out: wp.array2d(dtype=wp.float64),
):
    """sums_out[d, role[c]] += terms[d, c]: the terms (D, T) summed by role (REGULARISER, CONSTRAINT,
    GOAL) into ``sums_out`` (D, ROLE_COUNT) (zeroed)."""
    d, c = wp.tid()
    wp.atomic_add(sums_out, d, role[c], terms[d, c])


@wp.kernel
def objective_kernel(
    # Model:
    leak_weight: wp.float64,
    comfort_weight: wp.float64,
    regularisation_weight: wp.float64,
    leak_scale: wp.array(dtype=wp.float64),
    comfort_scale: wp.array(dtype=wp.float64),
    # Inputs:
    leak: wp.array(dtype=wp.float64),
    comfort: wp.array(dtype=wp.float64),
    role_sums: wp.array2d(dtype=wp.float64),
    # Outputs:
    objective_out: wp.array(dtype=wp.float64),
):
    """Eq. 14 per design, w1 E_leak / s1 + w2 E_comf / s2 + w3 E_regu + penalties + barriers + goals
    (s: the initial design's measures when normalised, else 1; ``role_sums`` (D, ROLE_COUNT) the shape
    terms by role)."""
    d = wp.tid()
    measures = leak_weight * leak[d] / leak_scale[d] + comfort_weight * comfort[d] / comfort_scale[d]
    total = measures + regularisation_weight * role_sums[d, REGULARISER]
    objective_out[d] = total + role_sums[d, CONSTRAINT] + role_sums[d, GOAL]
