"""Counts of what a solve asks of the device: kernel launches, graph launches, copies and fills,
host read-backs and array allocations.

On a GPU each kernel launch costs a few microseconds of host time and each read-back a
synchronisation, so for a small cushion their counts, not the arithmetic, set the latency
floor.  They are the same on every device, so the CPU measures them when no GPU is at hand.

    with count_device_work() as counts:
        solver.solve(state)
    counts.to_mapping()   # {"kernel_launches": ..., "read_backs": ..., ...}

Counting wraps Warp's public entry points for the duration of the ``with`` block (one block at
a time): ``wp.launch`` and ``wp.launch_tiled`` (kernel launches; inside a graph capture they are
recorded, not run), ``wp.capture_launch`` (graph launches), ``wp.copy`` and an array's
``zero_``, ``fill_`` and ``assign`` (copies and fills), an array's ``numpy()`` (a read-back:
a copy to the host and a wait for the device on a GPU, a view on the CPU), and ``wp.empty``,
``zeros``, ``ones``, ``full``, ``clone``, their ``*_like`` forms and ``wp.array`` made from data
(allocations: each a call into the allocator, and a buffer a captured graph cannot own unless it
persists; views of an array are not counted).
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import asdict, dataclass

import warp as wp

_LOCK = threading.Lock()


@dataclass
class DeviceWork:
    """What a block of code asked of the device (counts)."""

    kernel_launches: int = 0
    graph_launches: int = 0
    copies_and_fills: int = 0
    read_backs: int = 0
    allocations: int = 0

    def to_mapping(self) -> dict:
        return asdict(self)

    def per(self, count: int) -> dict:
        """Each count divided by ``count`` (per solve, per design step)."""
        return {k: v / max(count, 1) for k, v in asdict(self).items()}


@contextlib.contextmanager
def count_device_work():
    """Count the device work of the ``with`` block into the :class:`DeviceWork` it yields."""
    work = DeviceWork()
    array = wp.array
    targets = [
        (wp, "launch", "kernel_launches"),
        (wp, "launch_tiled", "kernel_launches"),
        (wp, "capture_launch", "graph_launches"),
        (wp, "copy", "copies_and_fills"),
        (array, "zero_", "copies_and_fills"),
        (array, "fill_", "copies_and_fills"),
        (array, "assign", "copies_and_fills"),
        (array, "numpy", "read_backs"),
        *((wp, name, "allocations") for name in _ALLOCATORS),
        (array, "__init__", "allocations", _counted_from_data),
    ]
    if not _LOCK.acquire(blocking=False):
        raise RuntimeError("count_device_work() blocks cannot nest or run in two threads at once")
    saved = [(owner, name, getattr(owner, name)) for owner, name, *_ in targets]
    try:
        for (owner, name, field, *wrap), (_, _, original) in zip(targets, saved):
            setattr(owner, name, (wrap[0] if wrap else _counted)(original, work, field))
        yield work
    finally:
        for owner, name, original in saved:
            setattr(owner, name, original)
        _LOCK.release()


_ALLOCATORS = ("empty", "zeros", "ones", "full", "clone", "empty_like", "zeros_like", "ones_like", "full_like")


def _counted_from_data(init, work: DeviceWork, field: str):
    """``wp.array.__init__`` counted where it allocates for data (not a view of a pointer)."""

    def counted(self, data=None, *args, **kwargs):
        if data is not None:
            setattr(work, field, getattr(work, field) + 1)
        return init(self, data, *args, **kwargs)

    return counted


def _counted(function, work: DeviceWork, field: str):
    def counted(*args, **kwargs):
        setattr(work, field, getattr(work, field) + 1)
        return function(*args, **kwargs)

    return counted
