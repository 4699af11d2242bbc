"""Several device arrays read back to the host at once: one synchronisation instead of one each.

On a GPU every ``array.numpy()`` is a copy to the host and a wait for the device; an evaluation
of the design map needs a dozen arrays after its solve (the measures' sums, the objective, the
terms, the forces, the positions).  :func:`read_back` copies them, on the device, into one byte
buffer (device-to-device copies, queued without a wait) and reads that buffer once; the host
gets NumPy arrays of the original shapes and element types.  On the CPU the copies cost a
memcpy of a few kilobytes.
"""

from __future__ import annotations

import numpy as np
import warp as wp

ALIGN = 8  # bytes: every array starts on a float64 boundary of the buffer


def read_back(*arrays: wp.array | None) -> list[np.ndarray | None]:
    """``[a.numpy() for a in arrays]`` with one read-back (``None`` stays ``None``).  The arrays
    must share one device; a non-contiguous one (a strided view) is copied contiguous first."""
    present = [a for a in arrays if a is not None]
    if not present:
        return [None] * len(arrays)
    device = present[0].device
    if any(a.device != device for a in present):
        raise ValueError("read_back: the arrays lie on different devices")
    layout, total = [], 0
    for a in present:
        a = a if a.is_contiguous else wp.clone(a)
        nbytes = a.capacity
        layout.append((a, total, nbytes))
        total += -(-nbytes // ALIGN) * ALIGN
    buffer = wp.empty(max(total, ALIGN), dtype=wp.uint8, device=device)
    for a, offset, nbytes in layout:
        if nbytes:
            raw = wp.array(ptr=a.ptr, dtype=wp.uint8, shape=(nbytes,), device=device)
            wp.copy(buffer, raw, dest_offset=offset, count=nbytes)
    host = buffer.numpy()
    out = iter(host[offset : offset + nbytes].view(_scalar(a)).reshape(_shape(a)) for a, offset, nbytes in layout)
    return [None if a is None else next(out).copy() for a in arrays]


def _scalar(a: wp.array):
    """The NumPy scalar type of ``a``'s elements (vec3d and mat33d: float64)."""
    return wp.dtype_to_numpy(a.dtype if wp.types.type_is_scalar(a.dtype) else a.dtype._wp_scalar_type_)


def _shape(a: wp.array) -> tuple:
    """The NumPy shape of ``a.numpy()``: the array's shape, then its element's (vec3d: 3; mat33d: 3, 3)."""
    element = getattr(a.dtype, "_shape_", ())
    return tuple(a.shape) + tuple(element)
