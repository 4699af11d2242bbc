"""The design map: design variables -> equilibrium -> objective, and its gradient (paper Sec. 5).

A :class:`DesignMap` is built once for a :class:`~warpmask.model.Model` whose designs all share
the variables (one cushion; several designs are several faces of one person, weighted, for
multi-expression design).  :meth:`DesignMap.evaluate` maps a variable vector z to the objective
of :mod:`warpmask.objective` and, on request, its gradient dE/dz by one of two paths
(:class:`GradientMethod`):

* ``ADJOINT``: solve the equilibrium to tolerance, then differentiate it implicitly.  With g the
  energy gradient (zero on the free nodes at equilibrium) and H = dg/dx the exact Hessian (K and
  the exact contact blocks), dE/dX = dE/dX|_x + lam^T df/dX with H lam = dE/dx|_X, f the elastic
  forces (the contact term does not depend on the rest shape X).  A ``wp.Tape`` records the maps
  z -> X (the swept surface) and (x, X) -> E once; it runs backward twice, first for dE/dx, then
  for the total with lam seeded on f.
* ``TAPE``: record the whole fixed-iteration solve (:meth:`SolverQuasiStatic.iterate_fixed`, warm
  started from the last accepted equilibrium) on a ``wp.Tape`` and run it backward.  This is the
  exact derivative of the truncated map, which tends to the equilibrium's as the iterations grow;
  its memory grows with them (:attr:`Evaluation.tape_bytes`).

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

from .cushion import ProfileParam
from .kernels import elastic as elastic_kernels
from .kernels import shape_terms as terms_kernels
from .measures import Measures, host_measures, measure_arrays
from .model import Model, State
from .objective import TERM_NAMES, ConstraintSettings, ObjectiveWeights, ShapeTerms, constraint_margins, flap_steps
from .solver import SolveMode, SolverQuasiStatic, SolverSettings, SolveReport, SolveStatus
from .sweep import SweptSurface, footprint_crossings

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


class DesignError(ValueError):
    """A design problem cannot be set up or its result violates a hard constraint."""


class GradientMethod(Enum):
    ADJOINT = "adjoint"
    TAPE = "tape"


@dataclass(kw_only=True)
class Evaluation:
    """One evaluation of the design map.  ``objective`` is inf where the design is invalid."""

    z: np.ndarray
    objective: float
    valid: bool
    reason: str = ""
    per_design: np.ndarray = field(default_factory=lambda: np.zeros(0))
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
        Weight of each design (face) in the objective; normalised to sum 1.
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
    ):
        if model.topology is None or not model.designs:
            raise DesignError("design needs a swept cushion model (built by ModelBuilder)")
        first = model.designs[0]
        for d in model.designs[1:]:
            if not (np.allclose(d.key_profiles, first.key_profiles) and np.allclose(d.control_points, first.control_points)):
                raise DesignError(f"{d.name}: every design of a multi-expression problem must start from the same cushion")
        if method is GradientMethod.ADJOINT and solver_settings.mode is not SolveMode.TOLERANCE:
            raise DesignError("the adjoint gradient needs an equilibrium: use a TOLERANCE solve")
        if method is GradientMethod.TAPE and solver_settings.mode is not SolveMode.FIXED:
            raise DesignError("the tape gradient records the fixed-iteration solve: use a FIXED solve")
        self.model = model
        self.method = method
        self.weights = weights
        self.constraints = constraints
        self.free_trajectory = free_trajectory
        self.device = model.device
        dc = model.design_count
        w = np.ones(dc) if expression_weights is None else np.asarray(expression_weights, dtype=np.float64)
        if w.shape != (dc,) or np.any(w < 0) or w.sum() <= 0:
            raise DesignError(f"expression weights must be {dc} non-negative numbers, not all zero; got {w}")
        self.expression_weights = w / w.sum()
        self.solver = SolverQuasiStatic(model, solver_settings)
        self.surface = model.surface
        self.sweeps = model.sweeps
        self.key_profiles0 = first.key_profiles.copy()
        self.control_points0 = first.control_points.copy()
        self.initial_volume = wp.clone(self.solver.volume)
        topo = model.topology
        edge = np.flatnonzero(topo.fixed & (topo.node_ijk[:, 2] == 0))
        curve = None
        if free_trajectory:
            rest = model.rest.numpy()
            curve = _densify(rest[:, edge], 8)
        self.fine = _FineShell(first, dc, self.device)
        self.terms = ShapeTerms(
            initial_profiles=np.repeat(self.key_profiles0[None], dc, axis=0),
            initial_volume=self.initial_volume,
            edge_nodes=edge,
            connector_curve=curve,
            weights=weights,
            constraints=constraints,
            thickness=first.thickness,
            fine_initial_volume=self.fine.initial if self.fine.active else None,
            fine_sign=self.fine.sign,
            device=self.device,
        )
        self.leak_scale = wp.ones(dc, dtype=wp.float64, device=self.device)
        self.comfort_scale = wp.ones(dc, dtype=wp.float64, device=self.device)
        self.warm = wp.clone(model.rest)
        if method is GradientMethod.TAPE:
            # The truncated solves start from a converged equilibrium of the initial design.
            self.solver.settings = replace(solver_settings, mode=SolveMode.TOLERANCE, newton_iterations=max(solver_settings.newton_iterations, 80))
            self.warm = self.solver.solve(model.state())[0].positions
            self.solver.settings = solver_settings
        self.z0 = np.zeros(self.variable_count)
        start = self.evaluate(self.z0)
        if not start.valid:
            raise DesignError(f"{first.name}: the initial design cannot be evaluated: {start.reason}")
        if weights.normalise:
            self.leak_scale = wp.array([max(t["E_leak"], 1e-300) for t in start.terms], dtype=wp.float64, device=self.device)
            self.comfort_scale = wp.array([max(t["E_comf"], 1e-300) for t in start.terms], dtype=wp.float64, device=self.device)
        self.accept(start)

    # -- variables -----------------------------------------------------------------------------
    @property
    def variable_count(self) -> int:
        p = self.key_profiles0.shape[0] * len(VARIABLE_COLUMNS)
        return p + (self.control_points0.size if self.free_trajectory else 0)

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Key profiles (P, 9) [mm, rad] and control points (K, 3) [mm] of variables z."""
        z = np.asarray(z, dtype=np.float64)
        if z.shape != (self.variable_count,):
            raise ValueError(f"z must have {self.variable_count} entries, got {z.shape}")
        p = self.key_profiles0.shape[0]
        kp = self.key_profiles0.copy()
        kp[:, list(VARIABLE_COLUMNS)] += z[: p * len(VARIABLE_COLUMNS)].reshape(p, -1) * VARIABLE_SCALE
        cp = self.control_points0.copy()
        if self.free_trajectory:
            cp += z[p * len(VARIABLE_COLUMNS):].reshape(cp.shape)
        return kp, cp

    def _pack_gradient(self, grad_kp: np.ndarray, grad_cp: np.ndarray) -> np.ndarray:
        """dE/dz from dE/d(key profiles) (D, P, 9) and dE/d(control points) (D, K, 3)."""
        g = (grad_kp.sum(axis=0)[:, list(VARIABLE_COLUMNS)] * VARIABLE_SCALE).ravel()
        if self.free_trajectory:
            g = np.concatenate([g, grad_cp.sum(axis=0).ravel()])
        return g

    def design_at(self, z: np.ndarray):
        """The CushionDesign of variables z."""
        kp, cp = self.unpack(z)
        frames = {self.model.resolution.n_t: int(self.sweeps[0]), self.fine.resolution.n_t: int(self.fine.sweeps[0])}
        return self.model.designs[0].copy(key_profiles=kp, control_points=cp, frame_sweeps=frames)

    # -- evaluation ----------------------------------------------------------------------------
    def accept(self, evaluation: Evaluation) -> None:
        """Warm-start later solves from this evaluation's equilibrium."""
        if evaluation.positions is not None:
            self.warm = wp.clone(evaluation.positions, requires_grad=False)

    def evaluate(self, z: np.ndarray, gradient: bool = False) -> Evaluation:
        """E(z) (and dE/dz with ``gradient``); an invalid design has E = inf and a reason."""
        start = time.perf_counter()
        solver, model = self.solver, self.model
        dc = model.design_count
        kp_host, cp_host = self.unpack(z)
        # The adjoint path records its own tapes after the solve (see _adjoint_gradient).
        record = gradient and self.method is GradientMethod.TAPE
        kp, cp = self._design_arrays(kp_host, cp_host, record)
        tape = wp.Tape() if record else None
        bytes0 = solver.allocated_bytes
        with _recording(tape):
            out, fine_volume, (terms, offset, distance) = self._shell(cp, kp, record)
        samples = out.sample_profiles.numpy()
        ratio = solver.volume.numpy() / self.initial_volume.numpy()
        ratio = np.minimum(ratio.min(axis=1), self.fine.ratio(fine_volume))[:, None]
        offset_host = offset.numpy()
        invalid = _invalid_shell(kp_host, samples, ratio, offset_host, out, self)
        if invalid:
            return Evaluation(z=np.array(z), objective=np.inf, valid=False, reason=invalid, seconds=time.perf_counter() - start)
        if self.method is GradientMethod.ADJOINT:
            state, report = solver.solve(State(positions=solver.pin(self.warm)))
            x = state.positions
            objective, forces, arrays = self._objective(x, terms, False)
        else:
            with _recording(tape):
                x0 = solver.pin(self.warm)
                x = solver.iterate_fixed(x0, requires_grad=record)
                objective, forces, arrays = self._objective(x, terms, record)
            solver.requires_grad = False
            s = solver.settings
            report = solver.report(x, s.newton_iterations, s.newton_iterations * s.cg_iterations, 0.0)
        measures = host_measures(model, arrays, forces)
        per_design = objective.numpy().copy()
        term_rows = terms.numpy()
        dist = None if distance is None else distance.numpy()
        term_maps, margins = [], []
        for d in range(dc):
            m: Measures = measures[d]
            row = {"E_leak": m.e_leak, "E_comf": m.e_comf}
            row.update({name: float(term_rows[d, i]) for i, name in enumerate(TERM_NAMES)})
            row["E_regu"] = float(term_rows[d, : terms_kernels.CONVEXITY].sum())
            term_maps.append(row)
            margins.append(constraint_margins(kp_host, samples[d], ratio[d], offset_host[d], None if dist is None else dist[d]))
        result = Evaluation(
            z=np.array(z),
            objective=float(np.dot(self.expression_weights, per_design)),
            valid=True,
            per_design=per_design,
            terms=term_maps,
            measures=measures,
            margins=margins,
            report=report,
            positions=x,
            rest=out.nodes,
            forces=forces,
            tape_bytes=solver.allocated_bytes - bytes0 if record else 0,
        )
        problem = _invalid_equilibrium(report, measures, per_design, converged=self.method is GradientMethod.ADJOINT)
        if problem:
            result.valid, result.reason, result.objective = False, problem, np.inf
        elif gradient and self.method is GradientMethod.ADJOINT:
            self._adjoint_gradient(result, x, terms, kp_host, cp_host)
        elif gradient:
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
        shape = self.terms.launch(kp, out.sample_profiles, self.solver.volume, out.nodes, fine_volume, requires_grad=requires_grad)
        return out, fine_volume, shape

    def _objective(self, x: wp.array, terms: wp.array, requires_grad: bool):
        """Launch the measures and Eq. 14 at positions x (on the current rest) with the shape
        ``terms``; returns the objective (D,), the elastic forces and the measure arrays."""
        solver, model, dev = self.solver, self.model, self.device
        forces, _ = solver.elastic_forces(x)
        arrays = measure_arrays(model, x, forces, requires_grad=requires_grad)
        objective = wp.zeros(model.design_count, dtype=wp.float64, device=dev, requires_grad=requires_grad)
        w = self.weights
        wp.launch(
            terms_kernels.objective_kernel,
            dim=model.design_count,
            inputs=[wp.float64(w.leak), wp.float64(w.comfort), wp.float64(w.regularisation), self.leak_scale, self.comfort_scale, arrays.leak, arrays.comfort, terms],
            outputs=[objective],
            device=dev,
        )
        return objective, forces, arrays

    def _design_arrays(self, kp_host: np.ndarray, cp_host: np.ndarray, requires_grad: bool):
        dc, dev = self.model.design_count, self.device
        kp = wp.array(np.repeat(kp_host[None], dc, axis=0), dtype=wp.float64, device=dev, requires_grad=requires_grad)
        cp = wp.array(np.repeat(cp_host[None], dc, axis=0), dtype=wp.vec3d, device=dev, requires_grad=requires_grad)
        return kp, cp

    def _seed(self) -> wp.array:
        return wp.array(self.expression_weights, dtype=wp.float64, device=self.device)

    def _adjoint_gradient(self, result: Evaluation, x_star: wp.array, terms: wp.array, kp_host: np.ndarray, cp_host: np.ndarray) -> None:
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
            objective, forces, _ = self._objective(solver.pin(x_star), terms, True)
        tape.backward(grads={objective: self._seed(), forces: lam})
        self._finish_gradient(result, kp, cp)
        tape.reset()

    def _finish_gradient(self, result: Evaluation, kp: wp.array, cp: wp.array) -> None:
        result.gradient = self._pack_gradient(kp.grad.numpy(), cp.grad.numpy())
        self.solver.requires_grad = False
        if not np.all(np.isfinite(result.gradient)):
            result.valid, result.reason, result.objective = False, "the gradient is not finite", np.inf


class _FineShell:
    """The shell at the export sampling (51 x 300), with the design's frames: its tets must stay
    positive too (the volume barrier covers them), so that the exported, finer shell of an
    optimised design is as valid as the simulated one."""

    def __init__(self, design, design_count: int, device):
        from .export import EXPORT_RESOLUTION
        from .tetmesh import build_topology

        res = self.resolution = EXPORT_RESOLUTION
        self.surface = SweptSurface.for_design(design, res, device)
        topology = build_topology(res)
        # The frames the export would choose for the initial design, kept fixed from then on.
        sweeps = design.sweeps_at(res.n_t)
        sweeps = self.surface.relaxation_sweeps(design, topology.tets) if sweeps is None else sweeps
        self.sweeps = np.full(design_count, sweeps, dtype=np.int32)
        self.device = device
        self.tets = wp.array(topology.tets, dtype=wp.int32, device=device)
        cp, kp = self.surface.design_arrays([design] * design_count)
        volume = self.volumes(cp, kp).numpy()
        self.sign = 1.0 if np.sum(volume < 0) <= volume.size // 2 else -1.0
        volume = self.sign * volume
        # A start whose fine shell is already invalid leaves the fine check off (the simulated shell's stays).
        self.active = bool(volume.min() > 0.0)
        # Ratios to a tenth of the mean at least: a tet that starts nearly flat is not held to its own sliver.
        floor = 0.1 * np.abs(volume).mean(axis=1, keepdims=True)
        self.initial = wp.array(np.maximum(volume, floor), dtype=wp.float64, device=device)

    def volumes(self, cp: wp.array, kp: wp.array, *, requires_grad: bool = False) -> wp.array:
        """Signed rest volumes (D, M) [mm^3] of the fine shell's tets."""
        out = self.surface.evaluate(cp, kp, self.sweeps, requires_grad=requires_grad)
        d, m = out.nodes.shape[0], self.tets.shape[0]
        inv_dm = wp.zeros((d, m), dtype=wp.mat33d, device=self.device, requires_grad=requires_grad)
        volume = wp.zeros((d, m), dtype=wp.float64, device=self.device, requires_grad=requires_grad)
        wp.launch(elastic_kernels.rest_shape_kernel, dim=(d, m), inputs=[out.nodes, self.tets], outputs=[inv_dm, volume], device=self.device)
        return volume

    def ratio(self, volume: wp.array) -> np.ndarray:
        """Least V / V0 per design (inf when the fine check is off)."""
        if not self.active:
            return np.full(volume.shape[0], np.inf)
        return (self.sign * volume.numpy() / self.initial.numpy()).min(axis=1)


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


def _invalid_shell(kp: np.ndarray, samples: np.ndarray, ratio: np.ndarray, offset: np.ndarray, out, design_map: DesignMap) -> str:
    """Why a rest shell is outside the feasible set (barriers infinite), or ''."""
    if not (np.all(np.isfinite(ratio)) and np.all(np.isfinite(samples))):
        return "the rest shell is not finite"
    if ratio.min() <= 0.0:
        return f"a rest tet is inverted (V / V0 = {ratio.min():.3g})"
    steps = flap_steps(samples.reshape(-1, samples.shape[-1])).min()
    if steps <= 0.0:
        return f"the flap is not a height field (x step {steps:.3g} mm)"
    if offset.min() <= 0.0:
        return f"a profile bends tighter than the shell thickness (1 + tau kappa = {offset.min():.3g}): the shell folds"
    if (kp[:, [ProfileParam.WALL_LENGTH, ProfileParam.FLAP_LENGTH]] <= 0.0).any():
        return "a profile tangent length is not positive"
    if design_map.free_trajectory:
        nodes, tangents = out.nodes.numpy(), out.tangents.numpy()
        for d, design in enumerate(design_map.model.designs):
            if footprint_crossings(nodes[d], tangents[d], design_map.model.resolution, design.normal):
                return "the rest shell folds over itself (profile planes cross)"
    return ""


def _invalid_equilibrium(report: SolveReport, measures: list, per_design: np.ndarray, *, converged: bool) -> str:
    """Why an equilibrium cannot be scored, or ''; ``converged``: it must have converged."""
    for d, status in enumerate(report.status):
        if status is SolveStatus.NON_FINITE:
            return "the fit diverged (non-finite positions)"
        if converged and status is SolveStatus.NOT_CONVERGED:
            return f"the fit did not converge (relative residual {report.relative_residual[d]:.2e})"
        if status is SolveStatus.NO_CONTACT or not measures[d].in_contact:
            return "the cushion does not touch the face"
    if not np.all(np.isfinite(per_design)):
        return "the objective is not finite"
    return ""
