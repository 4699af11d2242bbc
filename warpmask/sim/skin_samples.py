"""The face's exact signed distance sampled on its lattice h Z^3, kept for the next solver.

Every solver samples the distance to its face on a grid around its rest nodes
(:class:`~warpmask.sim.contact.Contact`); the samples sit on the face's lattice whatever the
box, so a solver on the same face (another size or placement of the cushion, a baseline
cushion, a design's final fit) can cut its box from samples taken before instead of querying
the mesh again: the same numbers, at the cost of a copy.  Sampling is the largest part of a
solver's set-up.

Only samples near the skin are exact.  A point's tricubic stencil reaches 2 sqrt(3) h from it, so
the interpolant at points within ``exact_distance`` of the skin uses exact samples alone when
every sample within the band ``exact_distance + 2 sqrt(3) h`` is exact; the mesh query searches
that band only (a search that finds nothing ends early), and a sample beyond it takes the
trilinear interpolation of exact samples on a coarser lattice, never less than the band in
magnitude (:func:`warpmask.kernels.contact.far_value`).  Outside the skin no contact acts out
there (phi > 0 either way); inside, a solver's exact distance reaches below its deepest rest
node (:func:`exact_distance_for`).  So the equilibrium is the one of exact samples everywhere,
and so is the path to it unless a Newton step drives a node deeper than any rest node (then
the path, by solve-tolerance amounts); ``tests/test_skin_samples.py`` checks both, and
``tools/bench.py skin-grid`` the time (a fifth of it on the default scene).
``exact_distance = inf`` samples exactly everywhere.

A miss samples the union of the boxes asked for so far, grown by :data:`GROW` mm on every side,
so that the next, slightly different box (another size, a tilted placement) is a hit.  At most
:data:`KEEP` grids are kept (least recently used dropped), each only while its face lives.
"""

from __future__ import annotations

import math
import weakref
from collections import OrderedDict

import numpy as np
import warp as wp

from warpmask.kernels import contact as contact_kernels

GROW = 10.0  # [mm] the margin a miss samples beyond the boxes asked for
KEEP = 8  # grids kept (per process, over faces, devices and spacings)
STENCIL_REACH = 2.0 * math.sqrt(3.0)  # [samples] the farthest sample of a point's tricubic stencil
MAX_COARSE = 8  # the far samples' coarse lattice is at most this many samples apart
DEPTH_MARGIN = 1.0  # [mm] exact samples reach this far below a solver's deepest rest node

_GRIDS: OrderedDict = OrderedDict()  # (id(face), device, spacing, exact distance) -> (weakref(face), lo (3,), values)


def exact_distance_for(depth: float, setting: float) -> float:
    """The exact distance [mm] for a solver whose rest nodes lie up to ``depth`` [mm] inside the
    skin: the least ``setting`` x 2^k at least DEPTH_MARGIN deeper (a ladder, so that solvers on
    one face share a few grids and a grid never depends on what was sampled before it)."""
    exact = float(setting)
    while math.isfinite(exact) and exact < depth + DEPTH_MARGIN:
        exact *= 2.0
    return exact


def exact_band(exact_distance: float, spacing: float) -> float:
    """The distance [mm] from the skin within which samples are exact, so that the interpolant
    within ``exact_distance`` [mm] of the skin uses exact samples alone."""
    return exact_distance + STENCIL_REACH * spacing


def coarse_factor(band: float, spacing: float) -> int:
    """The far samples' coarse lattice spacing in samples: the most (up to MAX_COARSE) whose cell
    diagonal is within ``band`` [mm], so that a far sample's coarse corners share its side of the
    skin; 1 where none is (then every sample is exact)."""
    if not math.isfinite(band):
        return 1
    return max(1, min(MAX_COARSE, int(band / (math.sqrt(3.0) * spacing))))


def lattice_box(lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The lattice indices [first, first + count) of the grid that covers [lo, hi] [mm] with the
    tricubic stencil's pad (two samples below, three above)."""
    first = np.floor(np.asarray(lo, dtype=np.float64) / spacing - 2.0).astype(np.int64)
    count = np.ceil((np.asarray(hi, dtype=np.float64) - first * spacing) / spacing).astype(np.int64) + 3
    return first, count


def skin_samples(
    query, first: np.ndarray, count: np.ndarray, spacing: float, exact_distance: float = math.inf
) -> wp.array:
    """The signed distance [mm] to ``query``'s face (a :class:`~warpmask.face.distance.FaceQuery`)
    at the lattice points first + (i, j, k), (i, j, k) < count: a new (count) array on its device,
    exact within :func:`exact_band` of the skin (the module's docstring)."""
    device = query.device
    key = (id(query.face), str(device), float(spacing), float(exact_distance))
    entry = _GRIDS.get(key)
    if entry is not None and entry[0]() is not query.face:  # another face took a freed id
        entry = None
    last = first + count
    if entry is None or (first < entry[1]).any() or (last > entry[1] + np.array(entry[2].shape)).any():
        grow = int(np.ceil(GROW / spacing))
        lo, hi = first - grow, last + grow
        if entry is not None:
            lo, hi = np.minimum(lo, entry[1]), np.maximum(hi, entry[1] + np.array(entry[2].shape))
        entry = (weakref.ref(query.face), lo, _sample(query, lo, hi - lo, spacing, exact_distance))
    _GRIDS[key] = entry
    _GRIDS.move_to_end(key)
    while len(_GRIDS) > KEEP:
        _GRIDS.popitem(last=False)
    block = wp.empty(tuple(int(n) for n in count), dtype=wp.float64, device=device)
    wp.launch(
        contact_kernels.copy_block_kernel,
        dim=block.shape,
        inputs=[entry[2], wp.vec3i(*(first - entry[1]).astype(np.int32))],
        outputs=[block],
        device=device,
    )
    return block


def _sample(query, first: np.ndarray, count: np.ndarray, spacing: float, exact_distance: float) -> wp.array:
    """A fresh (count) array of the samples at lattice points first + (i, j, k)."""
    device = query.device
    values = wp.empty(tuple(int(n) for n in count), dtype=wp.float64, device=device)
    band = exact_band(exact_distance, spacing)
    coarse = coarse_factor(band, spacing)
    if coarse == 1:
        wp.launch(
            contact_kernels.sample_grid_kernel,
            dim=values.shape,
            inputs=[query.field, wp.vec3i(*first.astype(np.int32)), wp.float64(spacing)],
            outputs=[values],
            device=device,
        )
        return values
    coarse_first = first // coarse  # the coarse cells cover the fine samples first .. first + count - 1
    coarse_count = (first + count - 1) // coarse + 2 - coarse_first
    coarse_values = wp.empty(tuple(int(n) for n in coarse_count), dtype=wp.float64, device=device)
    wp.launch(
        contact_kernels.sample_grid_kernel,
        dim=coarse_values.shape,
        inputs=[query.field, wp.vec3i(*coarse_first.astype(np.int32)), wp.float64(coarse * spacing)],
        outputs=[coarse_values],
        device=device,
    )
    wp.launch(
        contact_kernels.sample_band_kernel,
        dim=values.shape,
        inputs=[
            query.field,
            wp.vec3i(*first.astype(np.int32)),
            wp.float64(spacing),
            wp.float64(band),
            coarse_values,
            wp.vec3i(*coarse_first.astype(np.int32)),
            coarse,
        ],
        outputs=[values],
        device=device,
    )
    return values
