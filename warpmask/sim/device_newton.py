"""The tolerance solve's Newton loop with its control on the device: no read-back per step.

:meth:`~warpmask.sim.solver.SolverQuasiStatic._newton` (the host loop) reads the residual, the
slopes and the step back every Newton step and decides in Python.  For the linear material,
whose Newton systems K + C are solved exactly by the shell's band or by the block-Jacobi PCG to
an inexact (Eisenstat-Walker) tolerance (see :class:`~warpmask.sim.solver.Preconditioner`),
:class:`DeviceNewton` runs the same loop with the same arithmetic and the same per-design
decisions (``kernels/newton_control.py``; the PCG's checks between its chunks too) from
preallocated buffers, so it can run

* as a graph with a loop node on the device's flag (``wp.capture_while``; a CUDA graph with a
  conditional node from CUDA 12.4, Warp's CPU graph on the CPU), replayed: no read-back until
  the counts at the end, read with the solve report's table (:attr:`NewtonControl.GRAPH`; a
  workspace's first solve takes its first step as launches, which load the kernels a capture
  cannot);
* as one graph of a Newton step, launched while the flag read back between steps says so, where
  the CUDA driver has no conditional nodes (:attr:`NewtonControl.STEP_GRAPHS`; band steps only:
  the PCG's own loop needs one, so there the PCG path runs as launches);
* as plain launches, the flag read back between steps, where graphs are off
  (:attr:`NewtonControl.LAUNCHES`).

A solve from rest climbs the contact-weight ladder first (:mod:`warpmask.sim.ladder`): the
designs that start at rest solve at each level's weights to its tolerance, then all at their
own; the levels run inside the same graph (a conditional node on whether any design climbs),
their weights written in place and restored, their steps counted with the rest.

Every step of a design of a batch is its own: a design stops iterating once its residual is
below the tolerance or its line search finds no step (stagnation), each with its own contact
blocks, exactly as in the host loop; so a design's equilibrium does not depend on the others.

Shapes: D designs, N nodes; positions [mm], forces [N], energies [N mm], blocks [N/mm].
"""

from __future__ import annotations

from enum import Enum

import numpy as np
import warp as wp

from warpmask.kernels import elastic as elastic_kernels
from warpmask.kernels import line_search as line_search_kernels
from warpmask.kernels import newton_control as control_kernels
from warpmask.kernels import pcg as pcg_kernels
from warpmask.kernels import pressure as pressure_kernels
from warpmask.sim import ladder
from warpmask.sim.read_back import read_back


class NewtonControl(Enum):
    """Where a tolerance solve's Newton loop decides, and how it ran (``SolveReport.control``)."""

    HOST = "host"  # SolverQuasiStatic._newton: reads back every step
    GRAPH = "device-graph"  # one graph with a loop node on the device's flag
    STEP_GRAPHS = "device-step-graphs"  # a graph per Newton step, the flag read between steps
    LAUNCHES = "device-launches"  # plain launches, the flag read between steps
    FIXED = "fixed"  # SolveMode.FIXED: a fixed count of steps, nothing decided


class DeviceNewton:
    """Buffers and graphs of one solver's device-controlled Newton loop, for every rest shape the
    solver takes off a tape (its graphs read the solver's own buffers).

    ``solver`` is the :class:`~warpmask.sim.solver.SolverQuasiStatic` (linear material) and
    ``workspace`` its :class:`~warpmask.sim.pcg.PcgWorkspace`, whose band factor (where it has
    one) or PCG solves the Newton systems.
    """

    def __init__(self, solver, workspace):
        m = solver.model
        dev = m.device
        self.solver = solver
        self.workspace = workspace
        self.device = dev
        d, n = m.design_count, m.node_count
        vec = lambda: wp.zeros((d, n), dtype=wp.vec3d, device=dev)  # noqa: E731
        real = lambda shape=(d,): wp.zeros(shape, dtype=wp.float64, device=dev)  # noqa: E731
        flags = lambda: wp.zeros(d, dtype=wp.int32, device=dev)  # noqa: E731
        # positions [mm], forces [N] and steps [mm]
        self.x, self.x_next, self.u, self.p, self.retry = vec(), vec(), vec(), vec(), vec()
        self.elastic, self.force, self.contact, self.g, self.r, self.kp = (vec() for _ in range(6))
        self.scratch = vec()  # where a blocks-only evaluation writes the contact gradient (not read)
        self.block = wp.zeros((d, n), dtype=wp.mat33d, device=dev)  # contact blocks [N/mm]
        self.phi, self.phi_scratch = real((d, n)), real((d, n))  # [mm]
        self.energy, self.energy_scratch, self.half_pkp, self.force_dot_p = real(), real(), real(), real()
        self.parts = real((d, 3))
        self.relative, self.residual, self.slope, self.descent, self.step, self.cg_tolerance = (
            real() for _ in range(6)
        )
        self.curved, self.exact_ok, self.stalled, self.kinds, self.running, self.failed = (flags() for _ in range(6))
        # condition, Newton steps, band solves, PCG iterations, designs that climbed the ladder
        self.loop = wp.zeros(5, dtype=wp.int32, device=dev)
        self.level = wp.zeros(1, dtype=wp.int32, device=dev)  # the loop's level: a ladder's, then the solve's own
        self.tolerances = real((len(ladder.FACTORS) + 1,))  # each level's tolerance (relative residual)
        self.moved, self.climbing, self.any_climbing = flags(), flags(), wp.zeros(1, dtype=wp.int32, device=dev)
        self.base_weights = real((d, n))  # the solve's own contact weights [N/mm] while a ladder climbs
        self.changed = wp.zeros(1, dtype=wp.int32, device=dev)  # a design's contact blocks changed kind
        self.any_failed = wp.zeros(1, dtype=wp.int32, device=dev)  # a design's exact step is taken again
        steps = np.concatenate([[0.0], 0.5 ** np.arange(solver.settings.line_search_steps)])
        self.trial_steps = wp.array(steps, dtype=wp.float64, device=dev)
        self.trial_energy = real((d, steps.size))
        self.trial_residual = real((d, steps.size))
        # The step 0 and the first trials, the later ones only where a design met no Armijo
        # condition among those (a conditional part): most Newton steps take 1 or 1/2, and on the
        # CPU the trials' contact was a fifth of a fit.  The step chosen is the same.
        self.first_trials = max(2, min(solver.settings.line_search_first_trials, steps.size))
        self.more_trials = wp.zeros(1, dtype=wp.int32, device=dev)  # a design's choice needs the later trials
        self._graphs = {}  # (what, band mode) -> (the solver inputs it was captured on, its graph)
        self._warm = set()  # the band modes whose step kernels have loaded (a capture cannot load them)
        self._band = True  # the current solve's linear solver: the band, else the PCG
        self._loading = False  # a step run to load the kernels: its conditional parts run unread

    # -- the solve --------------------------------------------------------------------------------
    def solve(self, x: wp.array, *, band: bool, summary=None, climb: bool = False) -> tuple:
        """Newton to the solver's tolerance from ``x`` ((D, N) vec3d [mm], fixed nodes pinned),
        each step solved by the ``band`` or else by the PCG, with ``climb`` the designs that start
        at rest up the contact-weight ladder first; returns the positions (a new array),
        the Newton steps, the band solves, the PCG iterations, the designs that climbed, how it
        ran and the host copy of ``summary(positions)`` (a device array, read back with the
        loop's counts; None without)."""
        dev = wp.get_device(self.device)
        self._band = band
        wp.copy(self.x, x)
        conditional = dev.is_cpu or wp.is_conditional_graph_supported()

        def loop() -> None:
            if climb:
                self._ladder(lambda: self._repeat_while(self.loop, self._step))
            self._repeat_while(self.loop, self._step)

        if dev.is_capturing:  # inside a caller's graph: a loop node of that graph
            self._start()
            loop()
            control = NewtonControl.GRAPH
        elif not self.solver.settings.cuda_graphs or not (band or conditional):
            self._start()
            loop()
            control = NewtonControl.LAUNCHES
        else:
            self._start()
            if band not in self._warm:
                # A step run as launches loads every kernel of a step, which a capture cannot (a
                # step with no running design changes nothing), its conditional parts too (run
                # whatever their flags say: they change nothing then); the solve then starts
                # again, so that its path is that of every later solve.
                self._loading = True
                try:
                    self._step()
                finally:
                    self._loading = False
                self._warm.add(band)
                wp.copy(self.x, x)
                self._start()
            if conditional:
                wp.capture_launch(self._captured("loop" if not climb else "ladder", loop))
                control = NewtonControl.GRAPH
            else:
                step = self._captured("step", self._step)

                def steps() -> None:
                    while self.loop.numpy()[0]:
                        wp.capture_launch(step)

                if climb:
                    self._ladder(steps)
                steps()
                control = NewtonControl.STEP_GRAPHS
        counts, table = read_back(self.loop, None if summary is None else summary(self.x))
        newton, band_solves, cg, climbed = (int(v) for v in counts[1:])
        return wp.clone(self.x), newton, band_solves, cg, climbed, control, table

    def _ladder(self, run_level) -> None:
        """The contact-weight ladder of the designs that start at rest (their displacements ``u``
        just evaluated): at each level their weights scaled, the loop restarted at the level's tolerance
        and ``run_level()`` run; then every design restarted at its own weights and the solve's
        tolerance (a conditional part: nothing where no design climbs)."""
        self.moved.zero_()
        wp.launch(
            control_kernels.moved_from_rest_kernel,
            dim=self.u.shape,
            inputs=[self.u],
            outputs=[self.moved],
            device=self.device,
        )
        wp.launch(
            control_kernels.ladder_choice_kernel,
            dim=1,
            inputs=[self.moved],
            outputs=[self.climbing, self.any_climbing, self.loop],
            device=self.device,
        )

        def climb() -> None:
            weights = self.solver.contact.weights
            wp.copy(self.base_weights, weights)
            for level, factor in enumerate(ladder.FACTORS):
                wp.launch(
                    control_kernels.ladder_weights_kernel,
                    dim=weights.shape,
                    inputs=[wp.float64(factor), self.climbing, self.base_weights],
                    outputs=[weights],
                    device=self.device,
                )
                self._start(level=level, counts=False)
                run_level()
            wp.copy(weights, self.base_weights)
            self._start(counts=False)

        self._run_if(self.any_climbing, climb)

    def _repeat_while(self, flag: wp.array, body) -> None:
        """``body()`` while ``flag[0]`` (which it updates) is nonzero: a loop node inside a
        capture, else the flag read back before every pass."""
        if wp.get_device(self.device).is_capturing:
            wp.capture_while(flag, body)
            return
        while flag.numpy()[0]:
            body()

    def _captured(self, name: str, body) -> wp.Graph:
        """The graph of ``body`` for the current band mode (captured at first use, again where the
        solver's inputs moved; only the latest is kept)."""
        slot, key = (name, self._band), self._inputs()
        if slot not in self._graphs or self._graphs[slot][0] != key:
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                body()
            self._graphs[slot] = (key, capture.graph)
        return self._graphs[slot][1]

    def _inputs(self) -> tuple:
        """Where a captured graph reads what the solver may replace between solves: the contact
        weights (``set_contact_weights``), the therapy load (``set_pressure``) and the rest shape."""
        solver = self.solver
        return (solver.contact.weights.ptr, None if solver.load is None else solver.load.ptr, solver.rest.ptr)

    def _start(self, *, level: int | None = None, counts: bool = True) -> None:
        """Reset the per-design state at ``level`` (a ladder's; None: the solve's own) and
        evaluate the start: the loop's first condition.  With ``counts`` (a solve's start) the
        loop's counts are zeroed and the levels' tolerances set from the solver's settings (at
        launch, so a graph reads the settings of the solve it runs)."""
        s = self.solver.settings
        d = self.solver.model.design_count
        if counts:
            wp.launch(
                control_kernels.ladder_tolerances_kernel,
                dim=self.tolerances.shape,
                inputs=[wp.float64(ladder.level_tolerance(s.tolerance)), wp.float64(s.tolerance)],
                outputs=[self.tolerances],
                device=self.device,
            )
        wp.launch(
            control_kernels.newton_reset_kernel,
            dim=d,
            inputs=[wp.int32(len(ladder.FACTORS) if level is None else level), wp.int32(counts)],
            outputs=[self.curved, self.exact_ok, self.stalled, self.kinds, self.loop, self.level],
            device=self.device,
        )
        self._evaluate()

    def _step(self) -> None:
        """One Newton step of every running design, then the next evaluation and condition."""
        solver = self.solver
        m = solver.model
        dev = self.device
        d = m.design_count
        self._run_if(self.changed, self._blocks)  # the blocks of the kinds the evaluation chose
        wp.launch(
            pcg_kernels.negate_masked_kernel, dim=self.r.shape, inputs=[m.fixed, self.g], outputs=[self.r], device=dev
        )
        self._linear_step(self.p, self.running)
        self._slope(self.p)
        self.any_failed.zero_()
        wp.launch(
            control_kernels.exact_check_kernel,
            dim=d,
            inputs=[self.running, self.slope],
            outputs=[self.kinds, self.exact_ok, self.failed, self.any_failed],
            device=dev,
        )
        self._run_if(self.any_failed, self._retry)
        wp.launch(control_kernels.descent_slope_kernel, dim=d, inputs=[self.slope], outputs=[self.descent], device=dev)
        self._line_search()
        wp.launch(
            control_kernels.newton_advance_kernel,
            dim=1,
            inputs=[wp.int32(self._band), self.running, self.step, self.failed],
            outputs=[self.stalled, self.loop],
            device=dev,
        )
        wp.launch(
            pcg_kernels.axpy_kernel,
            dim=self.x.shape,
            inputs=[self.x, self.p, self.step],
            outputs=[self.x_next],
            device=dev,
        )
        wp.copy(self.x, self.x_next)
        self._evaluate()

    def _retry(self) -> None:
        """The designs whose exact step failed take it again with the projected blocks (the
        others keep their step: for them the factor and solve return at once)."""
        dev = self.device
        self._blocks()
        self._linear_step(self.retry, self.failed)
        wp.launch(
            pcg_kernels.select_kernel,
            dim=self.p.shape,
            inputs=[self.failed, self.retry, self.p],
            outputs=[self.u],
            device=dev,
        )
        wp.copy(self.p, self.u)
        self._slope(self.p)

    def _run_if(self, flag: wp.array, body) -> None:
        """``body()`` where ``flag[0]`` is nonzero: a conditional node inside a capture, else the
        flag read back (both bodies change nothing where their flag is zero, so the step that
        loads the kernels runs them unread)."""
        if wp.get_device(self.device).is_capturing:
            wp.capture_if(flag, body)
        elif self._loading or flag.numpy()[0]:
            body()

    # -- its parts (launches into the buffers) ---------------------------------------------------
    def _evaluate(self) -> None:
        """Gradient, energy, phi and residual at ``x``; which designs run and their next blocks;
        the loop's condition."""
        solver = self.solver
        s = solver.settings
        m = solver.model
        dev = self.device
        wp.launch(
            pcg_kernels.difference_kernel, dim=self.u.shape, inputs=[self.x, solver.rest], outputs=[self.u], device=dev
        )
        self.elastic.zero_()
        self.energy.zero_()
        wp.launch(
            elastic_kernels.elastic_forces_kernel,
            dim=(m.design_count, m.tet_count),
            inputs=[*solver._tet_inputs(), self.u],
            outputs=[self.elastic, self.energy],
            device=dev,
        )
        if solver.load is None:
            wp.copy(self.force, self.elastic)
        else:
            wp.launch(
                pressure_kernels.external_load_kernel,
                dim=self.force.shape,
                inputs=[solver.load, solver.rest, self.x, self.elastic],
                outputs=[self.force, self.energy],
                device=dev,
            )
        solver.contact.evaluate(
            self.x, self.kinds, gradient=self.contact, block=self.block, energy=self.energy, phi=self.phi
        )
        wp.launch(
            pcg_kernels.balance_kernel,
            dim=self.g.shape,
            inputs=[self.force, self.contact],
            outputs=[self.g],
            device=dev,
        )
        self.parts.zero_()
        self.changed.zero_()
        wp.launch(
            pcg_kernels.residual_parts_kernel,
            dim=self.g.shape,
            inputs=[m.fixed, solver.contact.weights, self.g, self.phi, self.force],
            outputs=[self.parts],
            device=dev,
        )
        wp.launch(
            control_kernels.newton_control_kernel,
            dim=m.design_count,
            inputs=[
                self.tolerances,
                self.level,
                wp.float64(s.curvature_below),
                wp.float64(s.exact_below),
                self.parts,
                self.stalled,
                self.exact_ok,
            ],
            outputs=[self.relative, self.residual, self.curved, self.running, self.kinds, self.changed],
            device=dev,
        )
        wp.launch(
            control_kernels.newton_condition_kernel,
            dim=1,
            inputs=[wp.int32(s.newton_iterations), self.running],
            outputs=[self.loop],
            device=dev,
        )

    def _blocks(self) -> None:
        """The contact blocks of each design's kind at ``x`` (the gradient and phi unchanged)."""
        self.energy_scratch.zero_()
        self.solver.contact.evaluate(
            self.x,
            self.kinds,
            gradient=self.scratch,
            block=self.block,
            energy=self.energy_scratch,
            phi=self.phi_scratch,
        )

    def _linear_step(self, out: wp.array, running: wp.array) -> None:
        """``out`` = (K + C)^-1 (-g) for the ``running`` designs, zero for the others: exact by the
        band, or by the PCG to 0.1 x each design's relative residual (within the settings'
        ``cg_tolerance`` and 1e-2), as the host loop."""
        ws = self.workspace
        if self._band:
            out.zero_()
            ws.band.factor(self.block, running)
            ws.band.solve(self.r, out, running)
            return
        s = self.solver.settings
        wp.launch(
            control_kernels.inexact_tolerance_kernel,
            dim=self.relative.shape[0],
            inputs=[wp.float64(s.cg_tolerance), wp.float64(1e-2), self.relative],
            outputs=[self.cg_tolerance],
            device=self.device,
        )
        step = ws.solve_on_device(
            self.r, self.block, s.cg_iterations, self.cg_tolerance, running, self.loop, self._repeat_while
        )
        wp.copy(out, step)

    def _slope(self, p: wp.array) -> None:
        self.slope.zero_()
        wp.launch(pcg_kernels.dot_kernel, dim=p.shape, inputs=[self.g, p], outputs=[self.slope], device=self.device)

    def _line_search(self) -> None:
        """The step per design (:meth:`SolverQuasiStatic._line_search_on_device`'s trials and
        choice, every input on the device)."""
        solver = self.solver
        m = solver.model
        dev = self.device
        self.kp.zero_()
        self.half_pkp.zero_()
        wp.launch(
            elastic_kernels.elastic_forces_kernel,
            dim=(m.design_count, m.tet_count),
            inputs=[*solver._tet_inputs(), self.p],
            outputs=[self.kp, self.half_pkp],
            device=dev,
        )
        self.force_dot_p.zero_()
        wp.launch(
            pcg_kernels.dot_kernel,
            dim=self.p.shape,
            inputs=[self.force, self.p],
            outputs=[self.force_dot_p],
            device=dev,
        )
        self.trial_energy.zero_()
        self.trial_residual.zero_()

        def trials(first: int, count: int) -> None:
            solver.contact.trials(
                self.x,
                self.p,
                self.trial_steps,
                self.force,
                self.kp,
                energy=self.trial_energy,
                residual_squared=self.trial_residual,
                first=first,
                count=count,
            )

        first = self.first_trials
        trials(0, first)
        later = self.trial_steps.shape[0] - first
        if later > 0:
            self.more_trials.zero_()
            wp.launch(
                line_search_kernels.more_trials_kernel,
                dim=m.design_count,
                inputs=[
                    self.trial_steps,
                    first,
                    self.energy,
                    self.force_dot_p,
                    self.half_pkp,
                    self.trial_energy,
                    self.trial_residual,
                    self.descent,
                    self.running,
                ],
                outputs=[self.more_trials],
                device=dev,
            )
            self._run_if(self.more_trials, lambda: trials(first, later))
        wp.launch(
            line_search_kernels.select_trial_kernel,
            dim=m.design_count,
            inputs=[
                self.trial_steps,
                self.energy,
                self.force_dot_p,
                self.half_pkp,
                self.trial_energy,
                self.trial_residual,
                self.residual,
                self.descent,
                self.running,
            ],
            outputs=[self.step],
            device=dev,
        )
