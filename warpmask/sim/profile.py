"""Where a run's time goes: wall-clock seconds per named part, the device synchronised at each
part's start and end so that a part's time includes the device work it launched.

    with profile_parts("cuda:0") as times:
        run_design(...)            # code inside marks its parts: ``with part("forward solve"): ...``
    times.to_mapping()             # {"set-up/forward solve": 0.41, ..., "other": 0.02, "total": 3.6} [s]

Times are exclusive: a part nested in another (``set-up/forward solve`` inside ``set-up``) is
counted under its own path only, so the parts and ``other`` (the time outside every part) add up
to ``total``.  Outside a ``profile_parts`` block, :func:`part` does nothing (no synchronisation),
so library code marks its parts at no cost.  One block at a time, in one thread.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field

import warp as wp

_ACTIVE: list = []  # the PartTimes of the open profile_parts block (at most one)


@dataclass
class PartTimes:
    """Exclusive seconds and call counts per part path ("outer/inner") of one profile."""

    device: str
    seconds: dict = field(default_factory=dict)
    calls: dict = field(default_factory=dict)
    total: float = 0.0
    _stack: list = field(default_factory=list)  # [path, resumed at] of the open parts, innermost last

    def _now(self) -> float:
        wp.synchronize_device(self.device)
        return time.perf_counter()

    def enter(self, name: str) -> None:
        now = self._now()
        if self._stack:
            path, resumed = self._stack[-1]
            self.seconds[path] = self.seconds.get(path, 0.0) + now - resumed
            name = f"{path}/{name}"
        self.calls[name] = self.calls.get(name, 0) + 1
        self._stack.append([name, now])

    def leave(self) -> None:
        now = self._now()
        path, resumed = self._stack.pop()
        self.seconds[path] = self.seconds.get(path, 0.0) + now - resumed
        if self._stack:
            self._stack[-1][1] = now

    def to_mapping(self) -> dict:
        """Seconds per part [s], with ``other`` (outside every part) and ``total``."""
        parts = dict(sorted(self.seconds.items()))
        return {**parts, "other": max(self.total - sum(parts.values()), 0.0), "total": self.total}


@contextlib.contextmanager
def profile_parts(device):
    """Profile the ``with`` block on ``device`` into the :class:`PartTimes` it yields."""
    if _ACTIVE:
        raise RuntimeError("profile_parts() blocks cannot nest")
    wp.init()
    times = PartTimes(device=str(device))
    start = times._now()
    _ACTIVE.append(times)
    try:
        yield times
    finally:
        times.total = times._now() - start
        _ACTIVE.clear()


@contextlib.contextmanager
def part(name: str):
    """Mark the ``with`` block as the part ``name`` of the open profile (if any)."""
    if not _ACTIVE:
        yield
        return
    times = _ACTIVE[0]
    times.enter(name)
    try:
        yield
    finally:
        times.leave()
