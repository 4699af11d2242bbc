"""The design map: design variables -> equilibrium -> objective, and its gradient (paper Sec. 5).

A :class:`DesignMap` is built once for a :class:`~warpmask.sim.model.Model` whose designs all share
the variables (one cushion; several designs are several faces of one person, weighted, for
multi-expression design).  :meth:`DesignMap.evaluate` maps a variable vector z to the objective
of :mod:`warpmask.design.objective` and, on request, its gradient dE/dz by one of two paths
(:class:`GradientMethod`):

* ``ADJOINT``: solve the equilibrium to tolerance, then differentiate it implicitly.  With g the
  energy gradient (zero on the free nodes at equilibrium) and H = dg/dx the exact Hessian (K and
  the exact contact blocks), dE/dX = dE/dX|_x + lam^T df/dX with H lam = dE/dx|_X, f the elastic
  forces (the contact term does not depend on the rest shape X).  A ``wp.Tape`` records the maps
  z -> X (the swept surface) and (x, X) -> E once; it runs backward twice, first for dE/dx, then
  for the total with lam seeded on f.
* ``TAPE``: record the whole fixed-iteration solve (:meth:`SolverQuasiStatic.iterate_fixed`, warm
  started from the last accepted equilibrium) on a ``wp.Tape`` and run it backward.  This is the
  exact derivative of the truncated map, which tends to the equilibrium's as the iterations grow
  (smoothly with the band's exact steps, :mod:`warpmask.sim.band_tape`); its memory grows with
  them (:attr:`Evaluation.tape_bytes`).

Variables z are the key-profile parameters other than the wall end b2 (on the connector: Eq. 17
holds exactly), 7 per key profile as in the paper's code, scaled to about a millimetre each
(theta by 0.1 rad); with ``free_trajectory`` the trajectory control points [mm] follow.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
import warp as wp

from warpmask.design.objective import ShapeTerms, constraint_margins
from warpmask.design.terms import TERMS, MarginInputs, Term, TermRole, build_equilibrium_terms, flap_steps
from warpmask.design.weights import ConstraintSettings, ObjectiveWeights
from warpmask.geometry.cushion import ProfileParam
from warpmask.geometry.sweep import EXPORT_RESOLUTION, SweptSurface, footprint_crossings
from warpmask.geometry.tetmesh import build_topology
from warpmask.kernels import elastic as elastic_kernels
from warpmask.kernels import shape_terms as terms_kernels
from warpmask.sim.measures import Measures, measure_arrays, measure_inputs, measures_from_host
from warpmask.sim.model import Model, State
from warpmask.sim.profile import part
from warpmask.sim.read_back import read_back
from warpmask.sim.solver import SolveMode, SolveReport, SolverQuasiStatic, SolverSettings, SolveStatus

#: The key-profile columns that are design variables (the wall end stays on the connector).
VARIABLE_COLUMNS = (
    ProfileParam.B0_X,
    ProfileParam.B0_Y,
    ProfileParam.THETA,
    ProfileParam.WALL_LENGTH,
    ProfileParam.FLAP_LENGTH,
    ProfileParam.FLAP_END_X,
    ProfileParam.FLAP_END_Y,
)
#: Scale of each variable column: a unit step of z moves a length 1 mm and theta 0.1 rad.
VARIABLE_SCALE = np.array([1.0, 1.0, 0.1, 1.0, 1.0, 1.0, 1.0])


FROM_REST_TOLERANCE = 1e-3
"""Relative gap of the objective from rest to the tracked one beyond which they are different
equilibria (equal equilibria agree to about the solve's tolerance, 1e-8)."""
CHECK_TOLERANCE = 1e-6  # relative residual of the from-rest check's solve (E then within ~1e-6 of converged)


class DesignError(ValueError):
    """A design problem cannot be set up or its result violates a hard constraint.

    ``invalid``: {design index: reason} of the designs that could not start (batch set-up)."""

    def __init__(self, message: str, *, invalid: dict | None = None):
        super().__init__(message)
        self.invalid = dict(invalid or {})


class GradientMethod(Enum):
    ADJOINT = "adjoint"
    TAPE = "tape"


class Coupling(Enum):
    """How the designs of a model share the variables."""

    SHARED = "shared"  # one cushion on every face, objective their weighted sum (multi-expression)
    INDEPENDENT = "independent"  # one cushion per face, each its own variables and objective (batch)


@dataclass(kw_only=True)
class Evaluation:
    """One evaluation of the design map.  ``objective`` is inf where the design is invalid.

    ``objective``, ``valid``, ``reason`` and ``gradient`` are those of the whole problem (with
    :attr:`Coupling.INDEPENDENT` designs: the sum, all valid, the first reason, the rows of
    ``design_gradient``); the ``design_*`` fields and ``per_design`` are per design.
    """

    z: np.ndarray
    objective: float
    valid: bool
    reason: str = ""
    per_design: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (D,) each design's E (inf: invalid)
    design_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (D,)
    design_reason: list = field(default_factory=list)  # (D,) '' where valid
    design_gradient: np.ndarray | None = None  # (D, n): row k = d(w_k E_k)/dz_k
    terms: list = field(default_factory=list)  # per design: E_leak, E_comf and the weighted terms
    measures: list = field(default_factory=list)  # per design: Measures
    margins: list = field(default_factory=list)  # per design: constraint margins
    report: SolveReport | None = None
    positions: wp.array | None = None  # (D, N) vec3d equilibrium [mm]
    rest: wp.array | None = None  # (D, N) vec3d rest shell [mm]
    forces: wp.array | None = None  # (D, N) vec3d elastic forces at the equilibrium [N]
    gradient: np.ndarray | None = None  # dE/dz
    adjoint_residual: float | None = None
    tape_bytes: int = 0
    seconds: float = 0.0
    tracked_objective: float | None = None  # where a from-rest check switched branch: the warm-started E
    design_tracked: np.ndarray | None = None  # (D,) the same per design (nan where it did not switch)

    def select(self, design: int, *, arrays: bool = True) -> "Evaluation":
        """The evaluation of one design alone (with copies of its rows of the device arrays;
        none without ``arrays``)."""
        k = int(design)  # a NumPy integer would make a Warp view's pointer a NumPy scalar
        gradient = None if self.design_gradient is None else self.design_gradient[k]
        return Evaluation(
            z=self.z[k] if self.z.ndim == 2 else self.z,
            objective=float(self.per_design[k]) if self.design_valid[k] else np.inf,
            valid=bool(self.design_valid[k]),
            reason=self.design_reason[k],
            per_design=self.per_design[k : k + 1],
            design_valid=self.design_valid[k : k + 1],
            design_reason=self.design_reason[k : k + 1],
            design_gradient=None if gradient is None else gradient[None],
            terms=self.terms[k : k + 1],
            measures=self.measures[k : k + 1],
            margins=self.margins[k : k + 1],
            report=None if self.report is None else self.report.select(k),
            positions=_row(self.positions, k, arrays),
            rest=_row(self.rest, k, arrays),
            forces=_row(self.forces, k, arrays),
            gradient=gradient,
            adjoint_residual=self.adjoint_residual,
            seconds=self.seconds,
            tracked_objective=(
                None
                if self.design_tracked is None or not np.isfinite(self.design_tracked[k])
                else float(self.design_tracked[k])
            ),
        )

    def summary(self) -> dict:
        """JSON-ready terms, margins and solve of every design."""
        return {
            "objective": self.objective if self.valid else None,
            "valid": self.valid,
            "reason": self.reason,
            "designs": [
                {"terms": t, "margins": m, "solve": self.report.to_mapping(d) if self.report else None}
                for d, (t, m) in enumerate(zip(self.terms, self.margins))
            ],
            "seconds": self.seconds,
        }


@dataclass(kw_only=True, frozen=True)
class CarriedDesign:
    """What a design of an INDEPENDENT map needs to go on in a map of other designs (a batch
    whose slots refill, :mod:`warpmask.commands.design_slots`): the terms row its objective is
    normalised by, its equilibrium at its start (the new map's start solve begins there, so it
    costs the design no Newton steps), and its last accepted equilibrium and variables.
    Positions (N, 3) [mm]; variables (n,)."""

    reference: dict
    start: np.ndarray
    warm: np.ndarray
    accepted: np.ndarray


class DesignMap:
    """z -> E(z) and dE/dz for the designs of ``model`` (all sharing z).

    Parameters
    ----------
    model : Model
        Its designs' initial shapes are the start; all must have the same key profiles and
        trajectory (one cushion on several faces).
    solver_settings : SolverSettings
        TOLERANCE for the adjoint path (a tight tolerance: the adjoint assumes equilibrium),
        FIXED for the tape path.
    weights, constraints : the objective's weights and the constraint settings.
    method : GradientMethod
    free_trajectory : bool
        Also vary the trajectory control points (the frames then move with it).
    expression_weights : (D,) float or None
        Weight of each design (face) in the objective; normalised to sum 1 (SHARED only).
    pressure : float
        Therapy pressure [MPa] on the air side of every step's rest shell (a dead load, so the
        gradient is exact); 0: none (the paper's fit).
    seal_pressure : float or None
        The equilibrium terms' target pressure [MPa] (default ``pressure``): the seal objective's,
        used where ``weights.strap`` or ``weights.seal`` > 0 (:mod:`warpmask.design.seal_objective`).
    contact_weights : (D, N) float or None
        Per-node contact weights [N/mm] (a soft-tissue layer's, :mod:`warpmask.therapy.tissue`, from the
        initial rest shell and held through the design); None: the solver's contact weight.
    terms : tuple of Term
        The objective's terms (default :data:`warpmask.design.terms.TERMS`): every shape term is
        evaluated (a column of the terms, reported by name); an equilibrium term where weighted.
    reference : list of dict or None
        The evaluation terms (one row per design: ``E_leak``, ``E_comf``, ``frame_force_N``) that
        normalise the measures and the held force; None: the initial design's.  Maps of several
        cushions given one reference have objectives on one scale (e.g. the sizes of a template).
    carried : dict or None
        {design index: :class:`CarriedDesign`} (INDEPENDENT only): designs that go on from an
        earlier map, each with its own normalisation, warm start and accepted variables, so that
        its steps are those it would take there.
    coupling : Coupling
        SHARED: z has n entries, one cushion for all designs.  INDEPENDENT: z is (D, n), each
        design its own cushion, objective and gradient (rows), each invalid on its own: an
        invalid design's rest shell falls back to its last accepted one for the solve, so that
        it cannot stop the others.
    """

    def __init__(
        self,
        model: Model,
        *,
        solver_settings: SolverSettings,
        weights: ObjectiveWeights = ObjectiveWeights(),
        constraints: ConstraintSettings = ConstraintSettings(),
        method: GradientMethod = GradientMethod.ADJOINT,
        free_trajectory: bool = False,
        expression_weights=None,
        coupling: Coupling = Coupling.SHARED,
        pressure: float = 0.0,
        contact_weights: np.ndarray | None = None,
        seal_pressure: float | None = None,
        terms: tuple[Term, ...] = TERMS,
        reference: list | None = None,
        carried: dict | None = None,
    ):
        carried = dict(carried or {})
        if carried and coupling is not Coupling.INDEPENDENT:
            raise DesignError("only the designs of an INDEPENDENT map can be carried into another map")
        if model.topology is None or not model.designs:
            raise DesignError("design needs a swept cushion model (built by ModelBuilder)")
        first = model.designs[0]
        if coupling is Coupling.SHARED:
            for d in model.designs[1:]:
                if not (
                    np.allclose(d.key_profiles, first.key_profiles)
                    and np.allclose(d.control_points, first.control_points)
                ):
                    raise DesignError(
                        f"{d.name}: every design of a multi-expression problem must start from the same cushion"
                    )
        elif {d.key_profiles.shape for d in model.designs} != {first.key_profiles.shape} or {
            d.control_points.shape for d in model.designs
        } != {first.control_points.shape}:
            raise DesignError(
                "every design of a batch needs the same number of key profiles and control points (one template)"
            )
        if method is GradientMethod.ADJOINT and solver_settings.mode is not SolveMode.TOLERANCE:
            raise DesignError("the adjoint gradient needs an equilibrium: use a TOLERANCE solve")
        if method is GradientMethod.TAPE and solver_settings.mode is not SolveMode.FIXED:
            raise DesignError("the tape gradient records the fixed-iteration solve: use a FIXED solve")
        self.model = model
        self.coupling = coupling
        self.method = method
        self.weights = weights
        self.constraints = constraints
        self.free_trajectory = free_trajectory
        self.device = model.device
        dc = model.design_count
        w = (
            np.ones(dc)
            if expression_weights is None or coupling is Coupling.INDEPENDENT
            else np.asarray(expression_weights, dtype=np.float64)
        )
        if w.shape != (dc,) or np.any(w < 0) or w.sum() <= 0:
            raise DesignError(f"expression weights must be {dc} non-negative numbers, not all zero; got {w}")
        self.expression_weights = w / w.sum() if coupling is Coupling.SHARED else w
        self.solver = SolverQuasiStatic(model, solver_settings)
        if contact_weights is not None:
            self.solver.set_contact_weights(contact_weights)
        self.registry = terms
        # The weighted equilibrium terms (the objective's kind: the seal objective's with strap or seal > 0).
        self.equilibrium_terms = build_equilibrium_terms(
            terms, model, weights=weights, constraints=constraints, pressure=seal_pressure or pressure
        )
        if pressure > 0.0:
            # The pressure on each step's rest air side, recomputed by set_rest (on its tape).
            self.solver.set_pressure(pressure)
        self.surface = model.surface
        self.sweeps = model.sweeps
        self.key_profiles0 = np.stack([d.key_profiles for d in model.designs]).astype(np.float64)  # (D, P, 9)
        self.control_points0 = np.stack([d.control_points for d in model.designs]).astype(np.float64)  # (D, K, 3)
        self.initial_volume = wp.clone(self.solver.volume)
        self.initial_volume_host = self.initial_volume.numpy()
        topo = model.topology
        edge = np.flatnonzero(topo.fixed & (topo.node_ijk[:, 2] == 0))
        curve = None
        if free_trajectory:
            rest = model.rest.numpy()
            curve = _densify(rest[:, edge], 8)
        self.fine = _FineShell(model.designs, self.device)
        self.shape_terms = ShapeTerms(
            initial_profiles=self.key_profiles0,
            initial_volume=self.initial_volume,
            edge_nodes=edge,
            connector_curve=curve,
            weights=weights,
            constraints=constraints,
            thickness=first.thickness,
            # The fine barrier is on where every design's fine shell starts valid (a batch's mixed start turns it off;
            # export still checks).
            fine_initial_volume=self.fine.initial if self.fine.active.all() else None,
            fine_sign=self.fine.sign,
            device=self.device,
            terms=terms,
        )
        self.regulariser_columns = [k for k, t in enumerate(self.shape_terms.terms) if t.role is TermRole.REGULARISER]
        self.reference = None  # the terms rows the measures are normalised by (normalise only)
        self.from_rest_checks = self.from_rest_switches = 0
        self.leak_scale = wp.ones(dc, dtype=wp.float64, device=self.device)
        self.comfort_scale = wp.ones(dc, dtype=wp.float64, device=self.device)
        self.warm = wp.clone(model.rest)
        if method is GradientMethod.TAPE:
            # The truncated solves start from a converged equilibrium of the initial design.
            self.solver.settings = replace(
                solver_settings, mode=SolveMode.TOLERANCE, newton_iterations=max(solver_settings.newton_iterations, 80)
            )
            self.warm = self.solver.solve(model.state())[0].positions
            self.solver.settings = solver_settings
        self.z0 = np.zeros(self.variable_count if coupling is Coupling.SHARED else (dc, self.variable_count))
        self.accepted = np.zeros((dc, self.variable_count))  # the last accepted variables of every design
        initial = None
        if carried:
            positions = self.warm.numpy()  # where a start solve begins: rest, or (TAPE) the equilibrium
            for k, c in carried.items():
                positions[k] = c.start
            initial = wp.array(positions, dtype=wp.vec3d, device=self.device)
        start = self.evaluate(self.z0, initial=initial)
        if not start.valid:
            bad = {k: r for k, r in enumerate(start.design_reason) if r}
            raise DesignError(
                "; ".join(
                    f"{model.designs[k].name}: the initial design cannot be evaluated: {r}" for k, r in bad.items()
                )
                or start.reason,
                invalid=bad,
            )
        self.start_terms, self.start_positions = start.terms, wp.clone(start.positions)
        if weights.normalise:
            rows = start.terms if reference is None else reference
            rows = [carried[k].reference if k in carried else r for k, r in enumerate(rows)]
            self.reference = rows  # the rows the objective is normalised by
            self.leak_scale = wp.array([max(t["E_leak"], 1e-300) for t in rows], dtype=wp.float64, device=self.device)
            self.comfort_scale = wp.array(
                [max(t["E_comf"], 1e-300) for t in rows], dtype=wp.float64, device=self.device
            )
            for e in self.equilibrium_terms:
                e.normalise(rows)
        self.accept(start)
        if carried:
            warm = self.warm.numpy()
            for k, c in carried.items():
                warm[k], self.accepted[k] = c.warm, c.accepted
            self.warm = wp.array(warm, dtype=wp.vec3d, device=self.device)

    def carry(self, design: int) -> CarriedDesign:
        """Design ``design``'s state, for a map of other designs to go on from (``carried``)."""
        k = int(design)
        return CarriedDesign(
            reference=(self.reference or self.start_terms)[k],
            start=self.start_positions.numpy()[k],
            warm=self.warm.numpy()[k],
            accepted=self.accepted[k].copy(),
        )

    # -- variables -----------------------------------------------------------------------------
    @property
    def variable_count(self) -> int:
        """Variables per design (all of them with SHARED coupling)."""
        p = self.key_profiles0.shape[1] * len(VARIABLE_COLUMNS)
        return p + (self.control_points0[0].size if self.free_trajectory else 0)

    def _rows(self, z: np.ndarray) -> np.ndarray:
        """Variables (D, n) of every design from z ((n,) SHARED, (D, n) INDEPENDENT)."""
        z = np.asarray(z, dtype=np.float64)
        dc, n = self.model.design_count, self.variable_count
        expected = (n,) if self.coupling is Coupling.SHARED else (dc, n)
        if z.shape != expected:
            raise ValueError(f"z must have the shape {expected}, got {z.shape}")
        return np.broadcast_to(z, (dc, n))

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Key profiles (D, P, 9) [mm, rad] and control points (D, K, 3) [mm] of variables z."""
        rows = self._rows(z)
        dc, p = self.key_profiles0.shape[:2]
        kp = self.key_profiles0.copy()
        kp[:, :, list(VARIABLE_COLUMNS)] += rows[:, : p * len(VARIABLE_COLUMNS)].reshape(dc, p, -1) * VARIABLE_SCALE
        cp = self.control_points0.copy()
        if self.free_trajectory:
            cp += rows[:, p * len(VARIABLE_COLUMNS) :].reshape(cp.shape)
        return kp, cp

    def _pack_gradient(self, grad_kp: np.ndarray, grad_cp: np.ndarray) -> np.ndarray:
        """Rows dE/dz_k (D, n) from dE/d(key profiles) (D, P, 9) and dE/d(control points) (D, K, 3)."""
        g = (grad_kp[:, :, list(VARIABLE_COLUMNS)] * VARIABLE_SCALE).reshape(grad_kp.shape[0], -1)
        if self.free_trajectory:
            g = np.concatenate([g, grad_cp.reshape(grad_cp.shape[0], -1)], axis=1)
        return g

    def designs_at(self, z: np.ndarray) -> list:
        """The CushionDesign of every design at variables z."""
        kp, cp = self.unpack(z)
        return [
            d.copy(
                key_profiles=kp[k],
                control_points=cp[k],
                frame_sweeps={
                    self.model.resolution.n_t: int(self.sweeps[k]),
                    self.fine.resolution.n_t: int(self.fine.sweeps[k]),
                },
            )
            for k, d in enumerate(self.model.designs)
        ]

    def design_at(self, z: np.ndarray):
        """The CushionDesign of variables z (SHARED: the one cushion)."""
        return self.designs_at(z)[0]

    # -- evaluation ----------------------------------------------------------------------------
    def accept(self, evaluation: Evaluation, designs=None) -> None:
        """Warm-start later solves from this evaluation's equilibrium, for ``designs`` (a (D,)
        bool mask or None: all)."""
        if evaluation.positions is None:
            return
        rows = self._rows(evaluation.z)
        if designs is None:
            self.warm = wp.clone(evaluation.positions, requires_grad=False)
            self.accepted = rows.copy()
            return
        mask = np.asarray(designs, dtype=bool)
        warm = self.warm.numpy()
        warm[mask] = evaluation.positions.numpy()[mask]
        self.warm = wp.array(warm, dtype=wp.vec3d, device=self.device)
        self.accepted[mask] = rows[mask]

    def check_from_rest(self, evaluation: Evaluation, designs=None) -> tuple[Evaluation, np.ndarray]:
        """The same variables solved from their own rest shell, as a patient puts the mask on.

        Every solve of a design is warm-started from the last accepted equilibrium; a contact
        problem can have more than one, and the tracked one need not be where the cushion lands
        from rest.  ``designs`` ((D,) bool, None: all) are the designs to check.  Returns the
        evaluation that stands for them and the (D,) mask of those it changed: ``evaluation``
        itself and no design where every checked from-rest objective agrees with it (to
        :data:`FROM_REST_TOLERANCE`), else the from-rest evaluation with its gradient (invalid
        where the solve from rest fails: that step is then refused), its ``design_tracked`` (and
        SHARED: ``tracked_objective``) the warm-started objectives.  Counted in
        ``from_rest_checks`` and ``from_rest_switches`` (per design)."""
        with part("from-rest check"):
            return self._check_from_rest(evaluation, designs)

    def _check_from_rest(self, evaluation: Evaluation, designs) -> tuple[Evaluation, np.ndarray]:
        dc = self.model.design_count
        mask = np.ones(dc, dtype=bool) if designs is None else np.asarray(designs, dtype=bool)
        if self.coupling is Coupling.SHARED:
            mask = np.ones(dc, dtype=bool)  # one cushion: its objective is the designs' sum
        self.from_rest_checks += int(mask.sum()) if self.coupling is Coupling.INDEPENDENT else 1
        settings = self.solver.settings
        # Telling two equilibria apart needs far less than the adjoint's residual; a switch is re-solved to it below.
        self.solver.settings = replace(settings, tolerance=max(settings.tolerance, CHECK_TOLERANCE))
        try:
            if self.coupling is Coupling.INDEPENDENT and not mask.all() and evaluation.positions is not None:
                # Only the checked designs start from rest; the others start at their equilibrium,
                # converged at once (each design's solve is its own), so they cost no Newton steps.
                start = self.solver.select_positions(mask, evaluation.rest, evaluation.positions)
                rest = self.evaluate(evaluation.z, initial=start)
            else:
                rest = self.evaluate(evaluation.z, from_rest=True)
        finally:
            self.solver.settings = settings
        if self.coupling is Coupling.SHARED:
            before, after, valid = np.array([evaluation.objective]), np.array([rest.objective]), np.array([rest.valid])
        else:
            before, after, valid = evaluation.per_design, rest.per_design, rest.design_valid
        with np.errstate(invalid="ignore"):
            agree = valid & (np.abs(after - before) <= FROM_REST_TOLERANCE * np.maximum(np.abs(before), 1e-300))
        moved = mask & ~np.broadcast_to(agree, mask.shape)
        if not moved.any():
            return evaluation, moved
        self.from_rest_switches += int(moved.sum()) if self.coupling is Coupling.INDEPENDENT else 1
        # The gradients at those equilibria (each solve starts there, converged).
        switched = self.evaluate(evaluation.z, True, initial=rest.positions) if rest.positions is not None else rest
        if self.coupling is Coupling.SHARED:
            switched.tracked_objective = evaluation.objective
            switched.design_tracked = np.asarray(evaluation.per_design, dtype=np.float64).copy()
        else:
            switched.design_tracked = np.where(moved, evaluation.per_design, np.nan)
        return switched, moved

    def evaluate(
        self, z: np.ndarray, gradient: bool = False, *, from_rest: bool = False, initial: wp.array | None = None
    ) -> Evaluation:
        """E(z) (and dE/dz with ``gradient``); an invalid design has E = inf and a reason.

        The equilibrium is solved from the last accepted one (warm), from the rest shell of z
        (``from_rest``) or from ``initial`` ((D, N) vec3d [mm])."""
        start = time.perf_counter()
        solver, model = self.solver, self.model
        dc = model.design_count
        kp_host, cp_host = self.unpack(z)
        # The adjoint path records its own tapes after the solve (see _adjoint_gradient).
        record = gradient and self.method is GradientMethod.TAPE
        reasons = [""] * dc
        for attempt in range(2):
            kp, cp = self._design_arrays(kp_host, cp_host, record)
            tape = wp.Tape() if record else None
            bytes0 = solver.allocated_bytes
            with part("shell"), _recording(tape):
                out, fine_volume, (terms, offset, distance) = self._shell(cp, kp, record)
                # What the host checks of the shell, in one read-back.
                shell = read_back(out.sample_profiles, solver.volume, fine_volume, offset)
                samples, volume, fine_host, offset_host = shell
                ratio = np.minimum((volume / self.initial_volume_host).min(axis=1), self.fine.ratio(fine_host))[:, None]
                invalid = _invalid_shells(kp_host, samples, ratio, offset_host, out, self)
            if not any(invalid):
                break
            if self.coupling is Coupling.SHARED or attempt == 1 or all(invalid):
                reason = next(r for r in invalid if r)
                return Evaluation(
                    z=np.array(z),
                    objective=np.inf,
                    valid=False,
                    reason=reason,
                    per_design=np.full(dc, np.inf),
                    design_valid=np.zeros(dc, dtype=bool),
                    design_reason=[r or reason for r in invalid],
                    seconds=time.perf_counter() - start,
                )
            # The others go on: an invalid design is solved on its last accepted shell and scored invalid.
            reasons = invalid
            bad = np.array([bool(r) for r in invalid])
            kp_fb, cp_fb = self.unpack(self.accepted)  # INDEPENDENT only: a SHARED design returned above
            kp_host, cp_host = (
                np.where(bad[:, None, None], kp_fb, kp_host),
                np.where(bad[:, None, None], cp_fb, cp_host),
            )
        if self.method is GradientMethod.ADJOINT:
            x0 = out.nodes if from_rest else (self.warm if initial is None else initial)
            with part("forward solve"):
                state, report = solver.solve(State(positions=solver.pin(x0)))
            x = state.positions
            with part("objective and measures"):
                objective, forces, arrays, reported = self._objective(x, terms, False)
        else:
            with _recording(tape):
                x0 = solver.pin(self.warm)
                with part("forward solve"):
                    x = solver.iterate_fixed(x0, requires_grad=record, tape=tape)
                with part("objective and measures"):
                    objective, forces, arrays, reported = self._objective(x, terms, record)
            solver.requires_grad = False
            report = solver.fixed_report(x, 0.0)
        with part("objective and measures"):
            # Everything the host needs of the equilibrium, in one read-back.
            inputs = measure_inputs(arrays, forces, x)
            host = read_back(*inputs, objective, terms, distance, *reported.values())
            measures = measures_from_host(model, host[: len(inputs)])
            per_design, term_rows, dist, *reported_rows = host[len(inputs) :]
            reported = dict(zip(reported, reported_rows))
        problems = _invalid_equilibria(report, measures, per_design, converged=self.method is GradientMethod.ADJOINT)
        reasons = [r or p for r, p in zip(reasons, problems)]
        design_valid = np.array([not r for r in reasons])
        term_maps, margins = [], []
        for d in range(dc):
            m: Measures = measures[d]
            row = {"E_leak": m.e_leak, "E_comf": m.e_comf, "total_force_N": m.total_force}
            row.update({name: float(term_rows[d, k]) for name, k in self.shape_terms.columns.items()})
            row["E_regu"] = float(term_rows[d, self.regulariser_columns].sum())
            row.update({name: float(value[d]) for name, value in reported.items()})
            term_maps.append(row)
            inputs = MarginInputs(
                profiles=kp_host[d],
                sample_profiles=samples[d],
                volume_ratio=ratio[d],
                offset_ratio=offset_host[d],
                boundary_distance=None if dist is None else dist[d],
            )
            margins.append(constraint_margins(inputs, self.registry))
        all_valid = bool(design_valid.all())
        result = Evaluation(
            z=np.array(z),
            objective=float(np.dot(self.expression_weights, per_design)) if all_valid else np.inf,
            valid=all_valid,
            reason=next((r for r in reasons if r), ""),
            per_design=np.where(design_valid, per_design, np.inf),
            design_valid=design_valid,
            design_reason=reasons,
            terms=term_maps,
            measures=measures,
            margins=margins,
            report=report,
            positions=x,
            rest=out.nodes,
            forces=forces,
            tape_bytes=solver.allocated_bytes - bytes0 if record else 0,
        )
        # One cushion: an invalid face makes the whole design invalid, with no gradient.
        if gradient and (all_valid or self.coupling is Coupling.INDEPENDENT):
            with part("gradient"):
                if self.method is GradientMethod.ADJOINT:
                    self._adjoint_gradient(result, x, terms, kp_host, cp_host)
                else:
                    tape.backward(grads={objective: self._seed()})
                    self._finish_gradient(result, kp, cp)
                    tape.reset()
        result.seconds = time.perf_counter() - start
        return result

    def _shell(self, cp: wp.array, kp: wp.array, requires_grad: bool):
        """The rest shell of the design arrays (set as the solver's rest), the fine shell's
        volumes and the shape terms (terms, 1 + tau kappa, connector-edge distances)."""
        out = self.surface.evaluate(cp, kp, self.sweeps, requires_grad=requires_grad)
        self.solver.set_rest(out.nodes, requires_grad=requires_grad)
        fine_volume = self.fine.volumes(cp, kp, requires_grad=requires_grad)
        shape = self.shape_terms.launch(
            kp, out.sample_profiles, self.solver.volume, out.nodes, fine_volume, requires_grad=requires_grad
        )
        return out, fine_volume, shape

    def _objective(self, x: wp.array, terms: wp.array, requires_grad: bool):
        """Launch the measures and Eq. 14 at positions x (on the current rest) with the shape
        ``terms`` (D, T), and the equilibrium terms; returns the objective (D,), the elastic
        forces, the measure arrays and the equilibrium terms' reported quantities {name: (D,)}."""
        solver, model, dev = self.solver, self.model, self.device
        phi = None
        if self.equilibrium_terms:
            _, _, _, phi, forces = solver.gradient(x)  # the equilibrium terms read the distances to the skin too
        else:
            forces, _ = solver.elastic_forces(x)
        arrays = measure_arrays(model, x, forces, requires_grad=requires_grad)
        d = model.design_count
        role_sums = wp.zeros((d, terms_kernels.ROLE_COUNT), dtype=wp.float64, device=dev, requires_grad=requires_grad)
        wp.launch(
            terms_kernels.role_sum_kernel,
            dim=terms.shape,
            inputs=[self.shape_terms.roles, terms],
            outputs=[role_sums],
            device=dev,
        )
        objective = wp.zeros(d, dtype=wp.float64, device=dev, requires_grad=requires_grad)
        w = self.weights
        wp.launch(
            terms_kernels.objective_kernel,
            dim=d,
            inputs=[
                wp.float64(w.leak),
                wp.float64(w.comfort),
                wp.float64(w.regularisation),
                self.leak_scale,
                self.comfort_scale,
                arrays.leak,
                arrays.comfort,
                role_sums,
            ],
            outputs=[objective],
            device=dev,
        )
        reported = {}
        for e in self.equilibrium_terms:
            reported.update(zip(e.reported, e.launch(forces, arrays.area, phi, objective, requires_grad=requires_grad)))
        return objective, forces, arrays, reported

    def _design_arrays(self, kp_host: np.ndarray, cp_host: np.ndarray, requires_grad: bool):
        """Device arrays of key profiles (D, P, 9) and control points (D, K, 3)."""
        dev = self.device
        kp = wp.array(np.ascontiguousarray(kp_host), dtype=wp.float64, device=dev, requires_grad=requires_grad)
        cp = wp.array(np.ascontiguousarray(cp_host), dtype=wp.vec3d, device=dev, requires_grad=requires_grad)
        return kp, cp

    def _seed(self) -> wp.array:
        return wp.array(self.expression_weights, dtype=wp.float64, device=self.device)

    def _adjoint_gradient(
        self, result: Evaluation, x_star: wp.array, terms: wp.array, kp_host: np.ndarray, cp_host: np.ndarray
    ) -> None:
        """dE/dz at the equilibrium x_star: dE/dx on one tape (on the current rest, with its shape
        ``terms``, which do not depend on x), H lam = dE/dx, then the total on a second tape with
        lam seeded on the elastic forces.  (Fresh tapes: ``Tape.zero`` does not clear the
        gradients of arrays allocated with ``requires_grad``.)"""
        solver = self.solver
        xs = wp.clone(x_star, requires_grad=True)
        tape = wp.Tape()
        solver.requires_grad = True
        with tape:
            objective, *_ = self._objective(solver.pin(xs), terms, True)
        tape.backward(grads={objective: self._seed()})
        lam, result.adjoint_residual = solver.adjoint_solve(x_star, xs.grad)
        tape.reset()
        kp, cp = self._design_arrays(kp_host, cp_host, True)
        tape = wp.Tape()
        with tape:
            _, _, (terms, _, _) = self._shell(cp, kp, True)
            objective, forces, _, _ = self._objective(solver.pin(x_star), terms, True)
        tape.backward(grads={objective: self._seed(), forces: lam})
        self._finish_gradient(result, kp, cp)
        tape.reset()

    def _finish_gradient(self, result: Evaluation, kp: wp.array, cp: wp.array) -> None:
        rows = self._pack_gradient(*read_back(kp.grad, cp.grad))
        self.solver.requires_grad = False
        finite = np.all(np.isfinite(rows), axis=1)
        for k in np.flatnonzero(~finite & result.design_valid):
            result.design_valid[k], result.design_reason[k], result.per_design[k] = (
                False,
                "the gradient is not finite",
                np.inf,
            )
        rows[~result.design_valid] = 0.0
        result.design_gradient = rows
        if self.coupling is Coupling.SHARED:
            result.gradient = rows.sum(axis=0)
        else:
            result.gradient = rows
        if not result.design_valid.all():
            result.valid, result.objective = False, np.inf
            result.reason = result.reason or next(r for r in result.design_reason if r)


class _FineShell:
    """The shell at the export sampling (51 x 300), with the design's frames: its tets must stay
    positive too (the volume barrier covers them), so that the exported, finer shell of an
    optimised design is as valid as the simulated one."""

    def __init__(self, designs: list, device):
        res = self.resolution = EXPORT_RESOLUTION
        self.surface = SweptSurface.for_design(designs[0], res, device)
        topology = build_topology(res)
        # The frames the export would choose for each initial design, kept fixed from then on.
        sweeps = [d.sweeps_at(res.n_t) for d in designs]
        sweeps = [self.surface.relaxation_sweeps(d, topology.tets) if s is None else s for d, s in zip(designs, sweeps)]
        self.sweeps = np.array(sweeps, dtype=np.int32)
        self.device = device
        self.tets = wp.array(topology.tets, dtype=wp.int32, device=device)
        cp, kp = self.surface.design_arrays(designs)
        volume = self.volumes(cp, kp).numpy()
        self.sign = 1.0 if np.sum(volume < 0) <= volume.size // 2 else -1.0
        volume = self.sign * volume
        # A start whose fine shell is already invalid leaves its fine check off (the simulated shell's stays).
        self.active = volume.min(axis=1) > 0.0
        # Ratios to a tenth of the mean at least: a tet that starts nearly flat is not held to its own sliver.
        floor = 0.1 * np.abs(volume).mean(axis=1, keepdims=True)
        self.initial_host = np.maximum(volume, floor)
        self.initial = wp.array(self.initial_host, dtype=wp.float64, device=device)

    def volumes(self, cp: wp.array, kp: wp.array, *, requires_grad: bool = False) -> wp.array:
        """Signed rest volumes (D, M) [mm^3] of the fine shell's tets."""
        out = self.surface.evaluate(cp, kp, self.sweeps, requires_grad=requires_grad)
        d, m = out.nodes.shape[0], self.tets.shape[0]
        inv_dm = wp.zeros((d, m), dtype=wp.mat33d, device=self.device, requires_grad=requires_grad)
        volume = wp.zeros((d, m), dtype=wp.float64, device=self.device, requires_grad=requires_grad)
        wp.launch(
            elastic_kernels.rest_shape_kernel,
            dim=(d, m),
            inputs=[out.nodes, self.tets],
            outputs=[inv_dm, volume],
            device=self.device,
        )
        return volume

    def ratio(self, volume: np.ndarray) -> np.ndarray:
        """Least V / V0 per design (inf where the fine check is off), ``volume`` (D, M) [mm^3] on the host."""
        return np.where(self.active, (self.sign * volume / self.initial_host).min(axis=1), np.inf)


def _row(array: wp.array | None, k: int, keep: bool) -> wp.array | None:
    """A copy of design k's row (1, ...) of a batch array (a Warp view does not keep its array alive)."""
    return None if array is None or not keep else wp.clone(array[k : k + 1])


@contextlib.contextmanager
def _recording(tape):
    if tape is None:
        yield
    else:
        with tape:
            yield


def _densify(points: np.ndarray, factor: int) -> np.ndarray:
    """A closed polyline (D, C, 3) with ``factor`` points per segment."""
    nxt = np.roll(points, -1, axis=1)
    s = np.arange(factor)[None, None, :, None] / factor
    return (points[:, :, None] * (1 - s) + nxt[:, :, None] * s).reshape(points.shape[0], -1, 3)


def _invalid_shells(
    kp: np.ndarray, samples: np.ndarray, ratio: np.ndarray, offset: np.ndarray, out, design_map: DesignMap
) -> list:
    """Per design: why its rest shell is outside the feasible set (barriers infinite), or ''."""
    nodes = tangents = None
    reasons = []
    for d in range(kp.shape[0]):
        reason = ""
        if not (np.all(np.isfinite(ratio[d])) and np.all(np.isfinite(samples[d]))):
            reason = "the rest shell is not finite"
        elif ratio[d].min() <= 0.0:
            reason = f"a rest tet is inverted (V / V0 = {ratio[d].min():.3g})"
        elif (steps := flap_steps(samples[d].reshape(-1, samples.shape[-1])).min()) <= 0.0:
            reason = f"the flap is not a height field (x step {steps:.3g} mm)"
        elif offset[d].min() <= 0.0:
            reason = (
                f"a profile bends tighter than the shell thickness (1 + tau kappa = {offset[d].min():.3g}): the "
                "shell folds"
            )
        elif (kp[d][:, [ProfileParam.WALL_LENGTH, ProfileParam.FLAP_LENGTH]] <= 0.0).any():
            reason = "a profile tangent length is not positive"
        elif design_map.free_trajectory:
            if nodes is None:
                nodes, tangents = out.nodes.numpy(), out.tangents.numpy()
            if footprint_crossings(
                nodes[d], tangents[d], design_map.model.resolution, design_map.model.designs[d].normal
            ):
                reason = "the rest shell folds over itself (profile planes cross)"
        reasons.append(reason)
    return reasons


def _invalid_equilibria(report: SolveReport, measures: list, per_design: np.ndarray, *, converged: bool) -> list:
    """Per design: why its equilibrium cannot be scored, or ''; ``converged``: it must have converged."""
    reasons = []
    for d, status in enumerate(report.status):
        reason = ""
        if status is SolveStatus.NON_FINITE:
            reason = "the fit diverged (non-finite positions)"
        elif converged and status is SolveStatus.NOT_CONVERGED:
            reason = f"the fit did not converge (relative residual {report.relative_residual[d]:.2e})"
        elif status is SolveStatus.NO_CONTACT or not measures[d].in_contact:
            reason = "the cushion does not touch the face"
        elif not np.isfinite(per_design[d]):
            reason = "the objective is not finite"
        reasons.append(reason)
    return reasons
