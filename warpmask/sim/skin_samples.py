"""The face's exact signed distance sampled on its lattice h Z^3, kept for the next solver.

Every solver samples the distance to its face on a grid around its rest nodes
(:class:`~warpmask.sim.contact.Contact`); the samples sit on the face's lattice whatever the
box, so a solver on the same face (another size or placement of the cushion, a baseline
cushion, a design's final fit) can cut its box from samples taken before instead of querying
the mesh again: the same numbers, at the cost of a copy.  Sampling is the largest part of a
solver's set-up (about 4 s for the default scene's 1 mm grid on one CPU core).

A miss samples the union of the boxes asked for so far, grown by :data:`GROW` mm on every side,
so that the next, slightly different box (another size, a tilted placement) is a hit.  At most
:data:`KEEP` grids are kept (least recently used dropped), each only while its face lives.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict

import numpy as np
import warp as wp

from warpmask.kernels import contact as contact_kernels

GROW = 10.0  # [mm] the margin a miss samples beyond the boxes asked for
KEEP = 8  # grids kept (per process, over faces, devices and spacings)

_GRIDS: OrderedDict = OrderedDict()  # (id(face), device, spacing) -> (weakref(face), lattice lo (3,), values)


def lattice_box(lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The lattice indices [first, first + count) of the grid that covers [lo, hi] [mm] with the
    tricubic stencil's pad (two samples below, three above)."""
    first = np.floor(np.asarray(lo, dtype=np.float64) / spacing - 2.0).astype(np.int64)
    count = np.ceil((np.asarray(hi, dtype=np.float64) - first * spacing) / spacing).astype(np.int64) + 3
    return first, count


def skin_samples(query, first: np.ndarray, count: np.ndarray, spacing: float) -> wp.array:
    """The signed distance [mm] to ``query``'s face (a :class:`~warpmask.face.distance.FaceQuery`)
    at the lattice points first + (i, j, k), (i, j, k) < count: a new (count) array on its device."""
    device = query.device
    key = (id(query.face), str(device), float(spacing))
    entry = _GRIDS.get(key)
    if entry is not None and entry[0]() is not query.face:  # another face took a freed id
        entry = None
    last = first + count
    if entry is None or (first < entry[1]).any() or (last > entry[1] + np.array(entry[2].shape)).any():
        grow = int(np.ceil(GROW / spacing))
        lo, hi = first - grow, last + grow
        if entry is not None:
            lo, hi = np.minimum(lo, entry[1]), np.maximum(hi, entry[1] + np.array(entry[2].shape))
        values = wp.empty(tuple(int(n) for n in hi - lo), dtype=wp.float64, device=device)
        wp.launch(
            contact_kernels.sample_grid_kernel,
            dim=values.shape,
            inputs=[query.field, wp.vec3i(*lo.astype(np.int32)), wp.float64(spacing)],
            outputs=[values],
            device=device,
        )
        entry = (weakref.ref(query.face), lo, values)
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
