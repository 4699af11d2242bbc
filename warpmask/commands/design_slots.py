"""Batch design in slots: a design that stops leaves its slot and the next face takes it.

A batch of faces designed together (:class:`~warpmask.design.map.Coupling.INDEPENDENT`, one
template) waits for its slowest design when its faces only start together: a face that stops
after 3 steps holds its place, evaluated at its accepted point, until the last one has taken 30.
:class:`DesignSlots` holds a fixed number of designs instead.  A design that stops (its step
limit, a relative decrease or gradient below tolerance, its line search exhausted) leaves its
slot; once ``refill`` slots are free, the next faces join the designs still going.

A refill builds the batch model and design map again for the designs in the slots
(:meth:`admit`).  Those going on are carried over (:class:`~warpmask.design.map.CarriedDesign`:
the same normalisation, warm start and accepted variables) with their optimiser state
(:class:`~warpmask.design.optimizer.BatchProblem`), so each design takes the steps it would take
alone, to the solve's tolerance.  A design's time is its share of each round it took part in
(the round's wall time over the designs in the slots) and of the set-up of every map it was in.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from warpmask.commands.design import batch_result, design_map_for, optimiser_hooks
from warpmask.commands.placement import SceneSetup
from warpmask.design.map import Coupling
from warpmask.design.optimizer import BatchProblem, iterate_batch
from warpmask.design.settings import DesignSettings
from warpmask.sim.solver import SolverSettings


@dataclass(kw_only=True)
class _Slot:
    setup: SceneSetup
    tag: object  # the caller's, handed back with the result
    problem: BatchProblem
    row: int  # its design's index in the current map
    seconds: float = 0.0  # its share of the rounds and set-ups it took part in [s]
    setup_seconds: float = 0.0  # its share of the set-ups of the maps it was in [s]
    checks: int = 0  # the from-rest checks of the maps it was in before the current one
    left: bool = False  # stopped and handed out; its row stays in the map until the next refill


class DesignSlots:
    """``size`` designs at most, each on its face's :class:`SceneSetup` (one template, the same
    settings), optimised together; see the module's text.  ``on_step(setup, record)`` reports
    each design's accepted steps."""

    def __init__(self, size: int, settings: DesignSettings, solver_settings: SolverSettings, *, on_step=None) -> None:
        if size < 1:
            raise ValueError(f"a batch needs at least one slot, got {size}")
        self.size = size
        self.settings = settings
        self.solver_settings = solver_settings
        self.on_step = on_step
        self.rows: list = []  # a _Slot per design of the current map
        self.map = None
        self.maps = 0  # the maps built (1 + the refills)
        self.carried = 0  # designs carried from one map into the next

    @property
    def slots(self) -> list:
        """The designs still in their slots, in the order of the current map's designs."""
        return [s for s in self.rows if not s.left]

    @property
    def free(self) -> int:
        return self.size - len(self.slots)

    @property
    def setups(self) -> list:
        """The setups of the designs in the slots: the first designs of the next :meth:`admit`'s model."""
        return [s.setup for s in self.slots]

    @property
    def tags(self) -> list:
        """The tags of the designs in the slots, in the order of :attr:`setups`."""
        return [s.tag for s in self.slots]

    def admit(self, model, setups: list, tags: list | None = None) -> None:
        """Let the designs of ``setups`` (each with a tag of the caller's, ``tags``) join those in
        the slots.  ``model`` is the batch model of the slots' setups followed by ``setups`` (each
        design on its face).  Raises :class:`~warpmask.design.map.DesignError` (its ``invalid``
        indexed as ``model``'s designs) where a new design cannot start; the slots are then as
        they were."""
        tags = list(tags) if tags is not None else [None] * len(setups)
        going = self.slots
        if len(setups) > self.free:
            raise ValueError(f"{len(setups)} designs do not fit the {self.free} free slots")
        if model.design_count != len(going) + len(setups):
            raise ValueError(f"the batch model has {model.design_count} designs, not {len(going) + len(setups)}")
        start = time.perf_counter()
        carried = {k: self.map.carry(s.row) for k, s in enumerate(going)}
        design_map = design_map_for(
            model, self.settings, self.solver_settings, coupling=Coupling.INDEPENDENT, carried=carried
        )
        for k, s in enumerate(going):
            s.checks += self.map.from_rest_checks
            s.row = k
        self.map = design_map
        self.maps += 1
        self.carried += len(going)
        self.rows = going + [
            _Slot(
                setup=setup, tag=tag, problem=BatchProblem(z=design_map.z0[len(going) + k].copy()), row=len(going) + k
            )
            for k, (setup, tag) in enumerate(zip(setups, tags))
        ]
        share = (time.perf_counter() - start) / len(self.rows)
        for s in self.rows:
            s.setup.model = model
            s.setup_seconds += share
            s.seconds += share

    def clear(self) -> None:
        """Empty every slot (their designs are given up: a caller that runs them again alone)."""
        self.rows, self.map = [], None

    def run(self, *, refill: int | None = None, rounds: int | None = None) -> list:
        """Iterate until every design has stopped, or with ``refill`` until that many slots are
        free, or after ``rounds`` batch evaluations (e.g. to let in a face whose set-up has just
        finished); the designs that stopped leave their slots.  Returns [(tag, DesignResult)] of
        those, in the order of the map's designs."""
        design_map, rows = self.map, self.rows
        if not self.slots:
            return []
        last, done_rounds = time.perf_counter(), 0
        taking_part = [s.problem.active for s in rows]  # in the round under way (one that stops in it too)

        def until(problems) -> bool:
            nonlocal last, done_rounds, taking_part
            done_rounds += 1
            now = time.perf_counter()
            share = (now - last) / max(sum(taking_part), 1)
            for s, part in zip(rows, taking_part):
                s.seconds += share if part else 0.0
            last, taking_part = now, [q.active for q in problems]
            if rounds is not None and done_rounds >= rounds:
                return True
            return refill is not None and sum(not s.left and not s.problem.active for s in rows) >= refill

        on_step = (lambda b, record: self.on_step(rows[b].setup, record)) if self.on_step else None
        iterate_batch(
            [s.problem for s in rows],
            design_map.evaluate,
            self.settings.optimiser,
            on_step=on_step,
            until=until,
            **optimiser_hooks(design_map, self.settings),
        )
        done = [s for s in rows if not s.left and not s.problem.active]
        designs = design_map.designs_at(np.stack([s.problem.z for s in rows]))
        out = []
        for s in done:
            s.left = True
            s.setup.model = design_map.model  # the model its result was designed in
            result = batch_result(
                s.setup,
                s.problem.result(),
                designs[s.row],
                self.settings,
                design_map.solver.settings,
                setup_seconds=s.setup_seconds,
                seconds=s.seconds,
                batch_checks=s.checks + design_map.from_rest_checks,
            )
            out.append((s.tag, result))
        return out
