"""Quasi-static mask-face fit (paper Eq. 7): Newton's method with an exact band solve or a PCG.

The equilibrium minimises E(x) = 1/2 (x - X)^T K (x - X) + w_c sum_free min(phi(x_i), 0)^2 [N mm]
over the free nodes (connector nodes fixed).  Each Newton step solves (K + C) p = -g with the
contact blocks C.  On a swept shell K + C is a periodic block band over the t-slices, factored
exactly every Newton step (:mod:`warpmask.sim.band`; on a tape :mod:`warpmask.sim.band_tape`);
elsewhere (a plain tet mesh, slices too large for the band) a matrix-free PCG applies K tet by tet.  Nearly
incompressible silicone (nu = 0.49) makes K badly conditioned for gradient methods; a Newton
step with an exact or inner PCG solve is insensitive to that.

Two modes (:class:`SolveMode`):

* ``TOLERANCE``: Newton until the relative residual ||f_free|| / ||f_contact|| is below
  ``tolerance``, inner PCG to a relative reduction ``cg_tolerance``, backtracking on the energy;
  for the linear material the loop's decisions are made on the device, so the whole solve is
  one graph and reads back once (:mod:`warpmask.sim.device_newton`);
* ``FIXED``: exactly ``newton_iterations`` Newton steps (exact band solves, else ``cg_iterations``
  PCG iterations each), each taking the least-energy step of {1, 1/2, ..., 1/2048, 0} chosen on
  the device, with no read-back, so the whole solve can be recorded on a ``wp.Tape`` or captured
  in a CUDA graph.

Every solve returns a :class:`SolveReport` with the residual, the deepest penetration, the
iterations and the time; a solve that did not reach its tolerance says so, and NaNs are caught.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
import warp as wp

from warpmask.kernels import elastic as elastic_kernels
from warpmask.kernels import line_search as line_search_kernels
from warpmask.kernels import neohookean as neohookean_kernels
from warpmask.kernels import newton_control as control_kernels
from warpmask.kernels import pcg as pcg_kernels
from warpmask.kernels import pressure as pressure_kernels
from warpmask.sim import ladder
from warpmask.sim.band import (
    BAND_MAX_UNKNOWNS,
    BLOCK_DIM,
    BandLayout,
    BandMethod,
    band_check,
    band_fits,
    band_method,
    slice_unknowns,
)
from warpmask.sim.band_tape import TapedBand
from warpmask.sim.contact import Contact, ContactBlock
from warpmask.sim.device_newton import DeviceNewton, NewtonControl
from warpmask.sim.material import ElasticHessian, MaterialModel
from warpmask.sim.model import Model, State
from warpmask.sim.pcg import CHUNK, HESSIAN_KERNELS, PcgWorkspace
from warpmask.sim.read_back import read_back

FIXED_LINE_SEARCH_STEPS = 12  # trial steps 1, 1/2, ..., 1/2048 of the fixed-iteration solve
# [N/mm]: the least weight whose measures are within 5 % of a stiff limit (docs/contact_weight.md).
DEFAULT_CONTACT_WEIGHT = 300.0
# The factors of a stalled design's contact weights in its continuation (SolverQuasiStatic.solve).
CONTACT_CONTINUATION = (*ladder.FACTORS, 1.0)  # a stalled solve's weights from rest, each to the tolerance


class SolveMode(Enum):
    TOLERANCE = "tolerance"
    FIXED = "fixed"


class Preconditioner(Enum):
    """How a tolerance or adjoint solve of a swept shell solves its linear systems."""

    BLOCK_JACOBI = "block-jacobi"  # a PCG with the 3x3 diagonal blocks of K + C
    BAND = "band"  # the factor of K + C's periodic block band: exact for K + C (sim.band)
    AUTO = "auto"  # BAND where the band fits (sim.band.band_fits), else BLOCK_JACOBI


class SolveStatus(Enum):
    CONVERGED = "converged"
    NOT_CONVERGED = "not-converged"
    NO_CONTACT = "no-contact"
    NON_FINITE = "non-finite"


@dataclass(kw_only=True, frozen=True)
class SolverSettings:
    """Settings of :class:`SolverQuasiStatic` (lengths in mm, weights in N/mm).

    The face's signed distance is sampled every ``grid_spacing`` mm over the box of the rest
    nodes within ``grid_band`` mm of the skin, grown by ``grid_margin`` mm (a node outside the
    box feels no contact); its interpolant is built from exact samples alone within
    ``grid_exact_distance`` mm of the skin (doubled until it reaches a millimetre below the
    deepest rest node), and from coarser ones farther out, where no contact acts
    (:mod:`warpmask.sim.skin_samples`; ``inf``: exact everywhere, at 4-5x the set-up).  The Newton step
    treats nodes within ``activation_margin`` mm outside the skin as touching (their Hessian
    block only; forces act where phi < 0).  For the Neo-Hookean model the Newton steps' elastic
    matrix is ``hessian`` (:class:`~warpmask.sim.material.ElasticHessian`): by default the
    projected Hessian, positive semi-definite per tet (so every PCG step is a descent direction)
    and the exact one where that is, so Newton converges quadratically at the end; the rest
    stiffness K, which resists the flap's rotations, stalls far from the equilibrium.  A
    fixed-iteration solve (the one a tape records) steps with K in place of the projected
    Hessian, whose SVD has no derivative where singular values repeat (as at rest).  The adjoint
    solve always uses the exact Hessian.  Once the
    relative residual is below ``curvature_below``, the tolerance solve's contact blocks add the
    skin's curvature (the positive semi-definite part of the exact contact Hessian): the
    Gauss-Newton blocks alone converge only linearly where the cushion sits deep in a curved
    skin, and the curvature far from the solution can steer Newton into a worse local minimum.
    Below ``exact_below`` they are the exact contact Hessian: the projection drops the skin's
    (negative) tangential curvature, and Newton with it converges only linearly, at about 0.4
    a step; with the exact blocks near the equilibrium (where K plus them is positive definite)
    the convergence is quadratic.  A design whose exact step is not a descent direction goes
    back to the projected blocks for the rest of its solve.
    A PCG that is not on a tape runs in place (:mod:`warpmask.sim.pcg`), replayed as graphs unless
    ``cuda_graphs`` is off (same results; off only to measure the gain; on the CPU, Warp's CPU
    graphs).  The tolerance and adjoint solves of a swept shell use the ``preconditioner``, and so
    does a fixed-iteration solve: the band's exact steps (recorded on a tape with their own
    backward pass, :mod:`warpmask.sim.band_tape`) unless it is ``BLOCK_JACOBI`` or the band does
    not fit; a plain tet mesh always uses the block-Jacobi PCG.
    A band is factored by ``band_method`` (:class:`~warpmask.sim.band.BandMethod`; AUTO: the
    cyclic reduction on a GPU, whose levels run a design's slices in parallel, and the serial
    walk on the CPU, whose one thread a block makes the walk the cheaper; the same factor), in
    thread blocks of ``band_block_dim`` threads (a GPU's tuning; the CPU runs a block on one thread).
    With ``device_control``, a tolerance solve of the linear material decides on the device
    (:mod:`warpmask.sim.device_newton`: the same steps, band or PCG, with no read-back per step,
    one graph where graphs are on); off, or for the Neo-Hookean model or on a tape, the host loop
    decides (the report's ``control`` says which ran).
    With ``ladder``, a tolerance solve's designs that start at rest first solve at a fraction of
    their contact weights, raised in steps (:mod:`warpmask.sim.ladder`;
    the report's ``ladder`` counts them).
    The line search tries the steps 1, 1/2, ... (``line_search_steps`` of them), each design taking
    the largest that meets Armijo's condition; the device loop evaluates the first
    ``line_search_first_trials`` slots (the step 0 among them) and the rest only where a design met
    no Armijo condition there: the same step, at a fraction of the trials' cost (at least
    ``line_search_steps + 1``: all at once).
    """

    mode: SolveMode = SolveMode.TOLERANCE
    contact_weight: float = DEFAULT_CONTACT_WEIGHT
    tolerance: float = 1e-6
    newton_iterations: int = 200
    cg_iterations: int = 400
    cg_tolerance: float = 1e-6
    line_search_steps: int = 12
    line_search_first_trials: int = 4
    max_distance: float = 1.0e3
    grid_spacing: float = 1.0
    grid_margin: float = 10.0
    grid_band: float = 25.0
    grid_exact_distance: float = 4.0
    activation_margin: float = 0.0
    hessian: ElasticHessian = ElasticHessian.PROJECTED
    curvature_below: float = 0.1
    exact_below: float = 1e-2
    cuda_graphs: bool = True
    preconditioner: Preconditioner = Preconditioner.AUTO
    band_method: BandMethod = BandMethod.AUTO
    band_block_dim: int = BLOCK_DIM
    device_control: bool = True
    ladder: bool = True


@dataclass(kw_only=True)
class SolveReport:
    """Outcome of a solve, per design where an array."""

    status: list
    relative_residual: np.ndarray
    residual_norm: np.ndarray  # [N]
    contact_force_norm: np.ndarray  # [N]
    max_penetration: np.ndarray  # [mm], >= 0
    newton_iterations: int
    cg_iterations: int
    time_s: float
    energy: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N mm]
    band_solves: int = 0  # exact band solves (Newton steps that needed no PCG iteration)
    continued: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # solved by the weight continuation
    control: str = NewtonControl.HOST.value  # where the Newton loop decided (NewtonControl values, '+' joined)
    ladder: int = 0  # designs that climbed the contact-weight ladder (sim.ladder)

    @property
    def converged(self) -> bool:
        return all(s is SolveStatus.CONVERGED for s in self.status)

    def select(self, design: int) -> "SolveReport":
        """The report of one design alone."""
        k = slice(design, design + 1)
        return replace(
            self,
            status=self.status[k],
            relative_residual=self.relative_residual[k],
            residual_norm=self.residual_norm[k],
            contact_force_norm=self.contact_force_norm[k],
            max_penetration=self.max_penetration[k],
            energy=self.energy[k] if self.energy.size else self.energy,
            continued=self.continued[k] if self.continued.size else self.continued,
        )

    def to_mapping(self, design: int = 0) -> dict:
        return {
            "status": self.status[design].value,
            "relative_residual": float(self.relative_residual[design]),
            "residual_norm_N": float(self.residual_norm[design]),
            "contact_force_norm_N": float(self.contact_force_norm[design]),
            "max_penetration_mm": float(self.max_penetration[design]),
            "energy_Nmm": float(self.energy[design]) if self.energy.size else None,
            "newton_iterations": self.newton_iterations,
            "cg_iterations": self.cg_iterations,
            "band_solves": self.band_solves,
            "newton_control": self.control,
            "weight_continuation": bool(self.continued[design]) if self.continued.size else False,
            "ladder_designs": self.ladder,
            "time_s": self.time_s,
        }


class SolverQuasiStatic:
    """Equilibrium of every cushion of a :class:`~warpmask.sim.model.Model` pressed onto its face."""

    def __init__(self, model: Model, settings: SolverSettings = SolverSettings()):
        self.model = model
        self.settings = settings
        self._grad = False  # allocate gradient buffers (set by solve / iterate_fixed)
        self._controls = []  # where the current solve's Newton loops decided (NewtonControl values)
        self._climbed = 0  # designs of the current solve that climbed the contact-weight ladder
        self._neo_hookean = model.material.model is MaterialModel.NEO_HOOKEAN
        self.allocated_bytes = 0  # bytes of the arrays the solver allocated (a tape keeps them all)
        self._gauss_newton = None  # (D,) int32 zeros: Gauss-Newton contact blocks everywhere
        self._trial_steps = None  # (T,) the device line search's step lengths, 0 first
        self.load = None  # (D, N) vec3d [N]: the therapy pressure's nodal forces (set_pressure)
        self._pressure = None  # (pressure (D,) [MPa], air-side triangles, positions or None for rest)
        self._own_rest = None  # rest, Dm^-1, volumes and elastic blocks off a tape (set_rest)
        self._own_load = None  # the pressure load off a tape (set_pressure)
        self._workspace = None  # the in-place PCG's buffers, made at the first solve off a tape
        self._rest_shapes = 0  # rest shapes set so far; the workspace's K is of the one it notes
        self._device_newton = None  # the device Newton loop's
        self.set_rest(model.rest)
        self.contact = Contact(model, settings)
        dev = model.device
        self.fixed_mask = model.fixed_mask
        self.band = None  # the shell's BandLayout where its linear systems are solved by the band
        if model.topology is not None and settings.preconditioner is not Preconditioner.BLOCK_JACOBI:
            asked = settings.preconditioner is Preconditioner.BAND
            if not band_fits(model.topology):
                if asked:
                    raise ValueError(
                        f"preconditioner 'band' needs at least 3 t-slices and at most {BAND_MAX_UNKNOWNS} unknowns "
                        f"a slice (this shell: {model.topology.resolution}); use 'auto' or 'block-jacobi'"
                    )
            elif (
                problem := band_check(
                    str(wp.get_device(dev)),
                    slice_unknowns(model.topology),
                    band_method(settings.band_method, dev),
                    settings.band_block_dim,
                )
            ) is None:
                self.band = BandLayout(model.topology, dev)
            elif asked:
                raise ValueError(f"preconditioner 'band': {problem}; use 'auto' or 'block-jacobi'")
            else:
                warnings.warn(f"{problem}: the solver uses the block-Jacobi PCG instead", RuntimeWarning, stacklevel=2)

    @property
    def requires_grad(self) -> bool:
        """Whether the arrays the solver allocates get gradient buffers (for a ``wp.Tape``)."""
        return self._grad

    @requires_grad.setter
    def requires_grad(self, value: bool) -> None:
        self._grad = bool(value)

    def set_rest(self, rest: wp.array, *, requires_grad: bool = False) -> None:
        """Use rest positions ``rest`` ((D, N) vec3d [mm]) from now on: a design step moves them.

        Recomputes Dm^-1, the rest volumes and the preconditioner's elastic blocks with Warp
        launches, so on a ``wp.Tape`` (``requires_grad``) gradients reach ``rest``: there in
        arrays of their own.  Off a tape they are written into the solver's own buffers (``rest``
        copied in), so the in-place PCG's and the device Newton loop's buffers and captured
        graphs, which read those buffers, serve every rest shape: a design step replays them.
        """
        m = self.model
        self._grad = requires_grad
        shape = (m.design_count, m.tet_count)
        if requires_grad:
            self.rest = rest
            self.inv_dm = self._zeros(wp.mat33d, shape)
            self.volume = self._zeros(wp.float64, shape)
            self.elastic_block = self._zeros(wp.mat33d)
        else:
            if self._own_rest is None:
                self._own_rest = (
                    wp.clone(rest, requires_grad=False),
                    wp.zeros(shape, dtype=wp.mat33d, device=m.device),
                    wp.zeros(shape, dtype=wp.float64, device=m.device),
                    wp.zeros((m.design_count, m.node_count), dtype=wp.mat33d, device=m.device),
                )
            else:
                wp.copy(self._own_rest[0], rest)
            self.rest, self.inv_dm, self.volume, self.elastic_block = self._own_rest
            self.elastic_block.zero_()
        wp.launch(
            elastic_kernels.rest_shape_kernel,
            dim=shape,
            inputs=[self.rest, m.tets],
            outputs=[self.inv_dm, self.volume],
            device=m.device,
        )
        wp.launch(
            elastic_kernels.elastic_diagonal_kernel,
            dim=shape,
            inputs=self._tet_inputs(),
            outputs=[self.elastic_block],
            device=m.device,
        )
        self._rest_shapes += 1
        if self._pressure is not None and self._pressure[2] is None:
            self._apply_pressure(self.rest)

    def set_contact_weights(self, weights: np.ndarray | None) -> None:
        """Per-node contact weights ((D, N) [N/mm]; None: the settings' ``contact_weight``):
        :meth:`warpmask.sim.contact.Contact.set_weights`."""
        self.contact.set_weights(weights)

    def set_pressure(self, pressure, *, on: wp.array | None = None, triangles: np.ndarray | None = None) -> None:
        """Load the cushion's air side with the therapy pressure ``pressure`` [MPa] (a number or
        (D,); ``None``: no load).

        The load is the pressure on the air-side triangles (``triangles`` (A, 3), default the
        shell's ``air_faces``) of the rest shell, recomputed by every :meth:`set_rest` (on its
        tape, so a design's gradient covers it), or of positions ``on`` ((D, N) vec3d [mm]: a
        follower load lagged by one solve), held until the next call.
        """
        m = self.model
        if pressure is None:
            self._pressure, self.load = None, None
            return
        values = np.broadcast_to(np.asarray(pressure, dtype=np.float64), (m.design_count,))
        if not np.isfinite(values).all() or (values < 0.0).any():
            raise ValueError(f"the therapy pressure must be finite and >= 0 [MPa], got {values.tolist()}")
        if triangles is None:
            if m.topology is None:
                raise ValueError("a plain tet mesh has no air side: pass the loaded triangles")
            triangles = m.topology.air_faces
        tris = wp.array(np.asarray(triangles, dtype=np.int32), dtype=wp.int32, device=m.device)
        self._pressure = (wp.array(values, dtype=wp.float64, device=m.device), tris, on)
        self._apply_pressure(self.rest if on is None else on)

    def _apply_pressure(self, positions: wp.array) -> None:
        pressure, tris, _ = self._pressure
        if self._grad:  # on a tape: an array of its own, so a gradient reaches the positions
            self.load = self._zeros(wp.vec3d)
        else:  # off it the solver's own buffer, which its captured graphs read
            if self._own_load is None:
                m = self.model
                self._own_load = wp.zeros((m.design_count, m.node_count), dtype=wp.vec3d, device=m.device)
            self.load = self._own_load
            self.load.zero_()
        wp.launch(
            pressure_kernels.pressure_load_kernel,
            dim=(self.model.design_count, tris.shape[0]),
            inputs=[tris, pressure, positions],
            outputs=[self.load],
            device=self.model.device,
        )

    def pin(self, x: wp.array) -> wp.array:
        """``x`` with the fixed nodes moved to the current rest positions."""
        out = self._zeros(wp.vec3d)
        wp.launch(
            pcg_kernels.pin_fixed_kernel,
            dim=out.shape,
            inputs=[self.model.fixed, x, self.rest],
            outputs=[out],
            device=self.model.device,
        )
        return out

    # -- building blocks (each a few launches, no read-back) --------------------------------
    def _tet_inputs(self) -> list:
        """The model inputs every per-tet elastic kernel takes: tets, Dm^-1, volumes, E, nu."""
        m = self.model
        return [m.tets, self.inv_dm, self.volume, wp.float64(m.material.young), wp.float64(m.material.poisson)]

    def _zeros(self, dtype, shape=None):
        m = self.model
        out = wp.zeros(shape or (m.design_count, m.node_count), dtype=dtype, device=m.device, requires_grad=self._grad)
        self.allocated_bytes += out.capacity * (2 if self._grad else 1)
        return out

    def elastic_forces(self, x: wp.array) -> tuple[wp.array, wp.array]:
        """-dU/dx [N] per node (-K (x - X) for the linear model) and U [N mm] per design; under a
        therapy pressure (:meth:`set_pressure`) its nodal forces are added to both (the load's
        potential -f . (x - X)): the forces are then the out-of-balance of all but contact."""
        f, energy = self._internal_forces(x)
        if self.load is None:
            return f, energy
        total = self._zeros(wp.vec3d)
        wp.launch(
            pressure_kernels.external_load_kernel,
            dim=total.shape,
            inputs=[self.load, self.rest, x, f],
            outputs=[total, energy],
            device=self.model.device,
        )
        return total, energy

    def _internal_forces(self, x: wp.array) -> tuple[wp.array, wp.array]:
        m = self.model
        if self._neo_hookean:
            f = self._zeros(wp.vec3d)
            energy = self._zeros(wp.float64, (m.design_count,))
            wp.launch(
                neohookean_kernels.neohookean_forces_kernel,
                dim=(m.design_count, m.tet_count),
                inputs=[*self._tet_inputs(), x],
                outputs=[f, energy],
                device=m.device,
            )
            return f, energy
        u = self._zeros(wp.vec3d)
        wp.launch(pcg_kernels.difference_kernel, dim=u.shape, inputs=[x, self.rest], outputs=[u], device=m.device)
        return self._minus_k(u)

    def _elastic_hessian(self, *, fixed: bool = False, exact: bool = False) -> ElasticHessian:
        """The elastic matrix of a Newton step (of a fixed-iteration solve if ``fixed``; the exact
        Hessian if ``exact``): always K for the linear model (its Hessian)."""
        if not self._neo_hookean:
            return ElasticHessian.REST_STIFFNESS
        if exact:
            return ElasticHessian.EXACT
        kind = self.settings.hessian
        return ElasticHessian.REST_STIFFNESS if fixed and kind is ElasticHessian.PROJECTED else kind

    def _minus_hessian(self, x: wp.array, v: wp.array, hessian: ElasticHessian | None = None) -> wp.array:
        """-H_elastic(x) v [N] (``hessian``: default the Newton steps'): -K v for the linear model."""
        hessian = self._elastic_hessian() if hessian is None else hessian
        if hessian is ElasticHessian.REST_STIFFNESS:
            return self._minus_k(v)[0]
        m = self.model
        out = self._zeros(wp.vec3d)
        wp.launch(
            HESSIAN_KERNELS[hessian],
            dim=(m.design_count, m.tet_count),
            inputs=[*self._tet_inputs(), x, v],
            outputs=[out],
            device=m.device,
        )
        return out

    def _minus_k(self, v: wp.array, *, record_tape: bool = True) -> tuple[wp.array, wp.array]:
        """-K v [N] and 1/2 v^T K v [N mm] per design; ``record_tape`` off: not on a recording tape,
        and in arrays with no gradient buffer that ``allocated_bytes`` does not count."""
        m = self.model
        if record_tape:
            f, energy = self._zeros(wp.vec3d), self._zeros(wp.float64, (m.design_count,))
        else:
            f = wp.zeros((m.design_count, m.node_count), dtype=wp.vec3d, device=m.device)
            energy = wp.zeros(m.design_count, dtype=wp.float64, device=m.device)
        wp.launch(
            elastic_kernels.elastic_forces_kernel,
            dim=(m.design_count, m.tet_count),
            inputs=[*self._tet_inputs(), v],
            outputs=[f, energy],
            device=m.device,
            record_tape=record_tape,
        )
        return f, energy

    def gradient(self, x: wp.array, *, blocks: np.ndarray | wp.array | None = None):
        """Energy gradient g [N] (elastic + contact), contact blocks [N/mm] (per design the
        :class:`ContactBlock` of ``blocks`` (D,) int32, default Gauss-Newton's), energy [N mm] and
        phi [mm]."""
        m = self.model
        if blocks is None:
            if self._gauss_newton is None:
                self._gauss_newton = wp.zeros(m.design_count, dtype=wp.int32, device=m.device)
            kinds = self._gauss_newton
        elif isinstance(blocks, wp.array):
            kinds = blocks
        else:
            kinds = wp.array(np.asarray(blocks, dtype=np.int32), dtype=wp.int32, device=m.device)
        f, energy = self.elastic_forces(x)
        contact = self._zeros(wp.vec3d)
        block = self._zeros(wp.mat33d)
        phi = self._zeros(wp.float64)
        self.contact.evaluate(x, kinds, gradient=contact, block=block, energy=energy, phi=phi)
        g = self._zeros(wp.vec3d)
        wp.launch(pcg_kernels.balance_kernel, dim=g.shape, inputs=[f, contact], outputs=[g], device=m.device)
        return g, block, energy, phi, f

    def contact_hessian(self, x: wp.array) -> wp.array:
        """The exact contact Hessian blocks at ``x`` ((D, N) mat33d [N/mm])."""
        block = self._zeros(wp.mat33d)
        self.contact.hessian(x, block=block)
        return block

    def adjoint_solve(
        self, x: wp.array, rhs: wp.array, *, tolerance: float = 1e-10, iterations: int = 4000
    ) -> tuple[wp.array, float]:
        """Solve H(x) lam = rhs on the free nodes (lam = 0 on fixed ones), H the exact Hessian of
        the energy at ``x`` (K plus the exact contact blocks); the adjoint of the equilibrium.

        Returns lam and the relative residual ||rhs - H lam|| / ||rhs|| actually reached.
        """
        m = self.model
        grad, self._grad = self._grad, False
        try:
            block = self.contact_hessian(x)
            minus = self._zeros(wp.vec3d)
            wp.launch(
                pcg_kernels.negate_masked_kernel,
                dim=minus.shape,
                inputs=[m.fixed, rhs],
                outputs=[minus],
                device=m.device,
            )
            r = self._zeros(wp.vec3d)
            wp.launch(pcg_kernels.negate_kernel, dim=r.shape, inputs=[minus], outputs=[r], device=m.device)
            exact = self._elastic_hessian(exact=True)

            def applied(lam):  # H lam [N], read back with rhs in one read-back
                hl = self._zeros(wp.vec3d)
                wp.launch(
                    pcg_kernels.hessian_apply_kernel,
                    dim=r.shape,
                    inputs=[m.fixed, lam, self._minus_hessian(x, lam, exact), block],
                    outputs=[hl],
                    device=m.device,
                )
                return read_back(r, hl)

            lam, _, _ = self._cg(x, r, block, iterations, tolerance, band=True, hessian=exact)
            rn, hn = applied(lam)
            if self.band is not None and not np.isfinite(hn).all():
                # K plus the exact contact blocks is not positive definite there: no Cholesky
                # factor; the block-Jacobi PCG (conjugate gradients need no definiteness to start).
                lam, _, _ = self._cg(x, r, block, iterations, tolerance, hessian=exact)
                rn, hn = applied(lam)
        finally:
            self._grad = grad
        scale = np.linalg.norm(rn)
        return lam, float(np.linalg.norm(rn - hn) / scale) if scale > 0 else 0.0

    def _cg(
        self,
        x: wp.array,
        r0: wp.array,
        block: wp.array,
        iterations: int,
        tolerance,
        scale: wp.array | None = None,
        *,
        band: bool = False,
        active=None,
        hessian: ElasticHessian | None = None,
    ):
        """Solve (H(x) + C) p = r0 from p = 0 (H: ``hessian``, default the Newton steps'
        elastic matrix, see :meth:`_elastic_hessian`); with a tolerance (one, or one per design), stop
        early (reads back).

        Without a tolerance, the iteration freezes once r.z falls 1e16-fold from its start or
        1e20-fold below ``scale`` (default: its own start), where the steps are round-off; a fixed-iteration solve
        passes its first residual's r.z as the scale, so that converged Newton steps stop too
        (their round-off would swamp a tape's gradient).  Returns the step, the iterations and
        the scale.

        The preconditioner uses the rest stiffness's diagonal blocks (exact for the linear model).
        Off a tape, the same iteration runs in place in a :class:`~warpmask.sim.pcg.PcgWorkspace`,
        with the band (an exact solve of K + C) if ``band`` (and the solver has one); there a
        design of a batch stops iterating once it has converged, and ``active`` (D,) bool
        leaves designs out from the start.
        """
        hessian = self._elastic_hessian() if hessian is None else hessian
        if not self._grad:
            return self._in_place_workspace().solve(
                x, r0, block, iterations, tolerance, scale, band=band, active=active, hessian=hessian
            )
        m = self.model
        dev = m.device
        shape = r0.shape
        dims = (m.design_count,)
        every = wp.ones(dims, dtype=wp.int32, device=dev)
        inv = self._zeros(wp.mat33d)
        wp.launch(
            pcg_kernels.invert_blocks_kernel,
            dim=shape,
            inputs=[m.fixed, self.elastic_block, block],
            outputs=[inv],
            device=dev,
        )
        step = self._zeros(wp.vec3d)
        r = r0
        z = self._zeros(wp.vec3d)
        wp.launch(pcg_kernels.precondition_kernel, dim=shape, inputs=[inv, r], outputs=[z], device=dev)
        rz = self._zeros(wp.float64, dims)
        wp.launch(pcg_kernels.dot_kernel, dim=shape, inputs=[r, z], outputs=[rz], device=dev)
        p = z
        if tolerance is not None:
            # A solve that reads back stops at its tolerance instead (zeros disable the freeze).
            rz_start = scale = wp.zeros_like(rz, requires_grad=False)
        else:
            rz_start = wp.clone(rz, requires_grad=False)
            scale = rz_start if scale is None else scale
        rz0 = rz.numpy().copy() if tolerance is not None else None
        done = 0
        for it in range(iterations):
            minus_kp = self._minus_hessian(x, p, hessian)
            hp = self._zeros(wp.vec3d)
            wp.launch(
                pcg_kernels.hessian_apply_kernel,
                dim=shape,
                inputs=[m.fixed, p, minus_kp, block],
                outputs=[hp],
                device=dev,
            )
            php = self._zeros(wp.float64, dims)
            wp.launch(pcg_kernels.dot_kernel, dim=shape, inputs=[p, hp], outputs=[php], device=dev)
            step_new, r_new = self._zeros(wp.vec3d), self._zeros(wp.vec3d)
            wp.launch(
                pcg_kernels.cg_step_kernel,
                dim=shape,
                inputs=[every, step, r, p, hp, rz, php, rz_start, scale],
                outputs=[step_new, r_new],
                device=dev,
            )
            step, r = step_new, r_new
            z = self._zeros(wp.vec3d)
            wp.launch(pcg_kernels.precondition_kernel, dim=shape, inputs=[inv, r], outputs=[z], device=dev)
            rz_new = self._zeros(wp.float64, dims)
            wp.launch(pcg_kernels.dot_kernel, dim=shape, inputs=[r, z], outputs=[rz_new], device=dev)
            p_new = self._zeros(wp.vec3d)
            wp.launch(
                pcg_kernels.cg_direction_kernel,
                dim=shape,
                inputs=[every, z, p, rz_new, rz, rz_start, scale],
                outputs=[p_new],
                device=dev,
            )
            p, rz = p_new, rz_new
            done = it + 1
            if tolerance is not None and done % 10 == 0:
                if np.all(rz.numpy() <= (tolerance**2) * np.maximum(rz0, 1e-300)):
                    break
        return step, done, scale

    def contact_field(self, points: np.ndarray, face: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The contact distance phi (P,) [mm] and its gradient (P, 3) at points (P, 3) [mm]
        (:meth:`warpmask.sim.contact.Contact.distance`)."""
        return self.contact.distance(points, face)

    # -- the solve -----------------------------------------------------------------------------
    def solve(
        self, state: State, *, requires_grad: bool = False, tape: wp.Tape | None = None
    ) -> tuple[State, SolveReport]:
        """Equilibrium from ``state`` (warm start; the fixed nodes stay where the state has them,
        see :meth:`pin`); returns the new state and its report.  A fixed-iteration solve with
        ``requires_grad`` takes the ``tape`` that records it (:meth:`iterate_fixed`)."""
        self._grad = requires_grad
        s = self.settings
        start = time.perf_counter()
        if s.mode is SolveMode.FIXED:
            x = self.iterate_fixed(state.positions, requires_grad=requires_grad, tape=tape)
            return State(positions=x), self.fixed_report(x, time.perf_counter() - start)
        band = self.band is not None
        solves = self._band_solves()
        self._controls = []
        self._climbed = 0
        x, newton, cg_total, table = self._newton(state.positions, band=band, summary=True, climb=s.ladder)
        if table is None:
            report = self.report(x, newton, cg_total, time.perf_counter() - start)
        else:  # read back with the device loop's counts
            report = self._report_from(table, newton, cg_total, time.perf_counter() - start)
        stalled = report.relative_residual > s.tolerance
        if band and stalled.any():
            # Exact Newton steps can walk into a trap of a contact field with a cliff (beside the
            # rim of a hole in the scan, where the contact stops); the designs that stalled start
            # again with the block-Jacobi PCG, whose inexact steps (Eisenstat-Walker) do not.
            x, more_newton, more_cg, _ = self._newton(self.select_positions(stalled, state.positions, x), band=False)
            newton, cg_total = newton + more_newton, cg_total + more_cg
            report = self.report(x, newton, cg_total, time.perf_counter() - start)
        stalled = np.array([st in (SolveStatus.NOT_CONVERGED, SolveStatus.NON_FINITE) for st in report.status])
        if stalled.any():
            x, more_newton, more_cg = self._continuation(state.positions, x, stalled, band=band)
            report = self.report(x, newton + more_newton, cg_total + more_cg, time.perf_counter() - start)
            report.continued = stalled
        report.band_solves = self._band_solves() - solves
        report.control = "+".join(dict.fromkeys(self._controls))
        report.ladder = self._climbed
        return State(positions=x), report

    def _continuation(self, start: wp.array, x: wp.array, stalled: np.ndarray, *, band: bool):
        """The ``stalled`` designs solved again from ``start`` with their contact weights raised
        along :data:`CONTACT_CONTINUATION`, each level from the last one's equilibrium (the others
        stay at ``x``, converged); returns the positions and the Newton and PCG iterations.

        A stiff penalty where the flap's edge meets a concave crease of the skin (the nose-cheek
        fold) makes a contact energy whose Newton steps from rest find no descent; a soft one
        lets the edge slide out of the fold first, and each raise is a small correction."""
        restart = self.select_positions(stalled, start, x)
        return self._at_weight_levels(restart, stalled, CONTACT_CONTINUATION, band=band)

    def _at_weight_levels(self, x: wp.array, designs: np.ndarray, factors, *, band: bool, tolerance=None):
        """Newton from ``x`` once per factor of ``factors``, each level from the last one's end,
        the ``designs`` ((D,) bool) at that fraction of their contact weights and the others at
        their own, to ``tolerance`` (None: the settings'); the weights and settings are restored
        after.  Returns the positions and the Newton and PCG iterations."""
        weights, settings = self.contact.weights_host.copy(), self.settings
        newton = cg = 0
        try:
            if tolerance is not None:
                self.settings = replace(settings, tolerance=tolerance)
            for factor in factors:
                self.contact.set_weights(np.where(designs[:, None], factor * weights, weights))
                x, more_newton, more_cg, _ = self._newton(x, band=band)
                newton, cg = newton + more_newton, cg + more_cg
        finally:
            self.contact.set_weights(weights)
            self.settings = settings
        return x, newton, cg

    def select_positions(self, mask: np.ndarray, chosen: wp.array, other: wp.array) -> wp.array:
        """Per design, ``chosen`` where ``mask`` (D,) is true and ``other`` elsewhere ((D, N) vec3d)."""
        out = self._zeros(wp.vec3d)
        flags = wp.array(np.asarray(mask).astype(np.int32), dtype=wp.int32, device=self.model.device)
        wp.launch(
            pcg_kernels.select_kernel,
            dim=out.shape,
            inputs=[flags, chosen, other],
            outputs=[out],
            device=self.model.device,
        )
        return out

    def _in_place_workspace(self) -> PcgWorkspace:
        """The in-place PCG's workspace for a solve off a tape, on the solver's own buffers (which
        its graphs and the device Newton loop's read): a rest shape a tape set is copied into them
        first, and K's band is assembled again where the rest shape moved since the last solve."""
        if self.rest is not self._own_rest[0]:  # a tape's arrays, its gradient buffers off since
            self.set_rest(self.rest)
        if self._workspace is None:
            self._workspace = PcgWorkspace(self, graphs=self.settings.cuda_graphs, band=self.band)
        elif self._workspace.rest_shape != self._rest_shapes:
            self._workspace.set_rest()
        self._workspace.rest_shape = self._rest_shapes
        return self._workspace

    def _band_solves(self) -> int:
        """Exact band solves made so far by this solver's workspace (0 before it has one)."""
        return self._workspace.band_solves if self._workspace is not None else 0

    def _newton(self, x: wp.array, *, band: bool, summary: bool = False, climb: bool = False):
        """Newton to tolerance from ``x``, with ``climb`` up the contact-weight ladder first where a
        design starts at rest; returns the positions, the Newton and PCG iterations and,
        with ``summary`` where the loop ran on the device, the report's table of the positions
        (:meth:`_summary_table`, read back with the loop's counts; else None)."""
        s = self.settings
        m = self.model
        if s.device_control and not self._neo_hookean and not self._grad and s.cg_iterations % CHUNK == 0:
            return self._newton_on_device(x, band=band, summary=summary, climb=climb)
        if climb and not self._grad:
            x, newton, cg = self._climb(x, band=band)
            x, more_newton, more_cg, table = self._newton(x, band=band, summary=summary)
            return x, newton + more_newton, cg + more_cg, table
        self._controls.append(NewtonControl.HOST.value)
        # Every choice below is made per design, so a design of a batch takes the Newton steps
        # it takes alone (a batch-wide choice would make its equilibrium depend on the others
        # wherever the contact problem has more than one).
        cg_total = 0
        newton = 0
        curved = np.zeros(m.design_count, dtype=bool)  # the skin's curvature is in the blocks
        kinds = np.full(m.design_count, ContactBlock.GAUSS_NEWTON)
        exact_ok = np.ones(m.design_count, dtype=bool)  # no exact step of this design failed yet
        for newton in range(1, s.newton_iterations + 1):
            g, block, energy, phi, f = self.gradient(x, blocks=kinds)
            rel, res, _ = self._residual(g, phi, f)
            curved |= rel <= s.curvature_below
            if np.all(rel <= s.tolerance):
                newton -= 1
                break
            wanted = np.where(
                curved,
                np.where((rel <= s.exact_below) & exact_ok, ContactBlock.EXACT, ContactBlock.PROJECTED),
                ContactBlock.GAUSS_NEWTON,
            )
            if (wanted != kinds).any():
                kinds = wanted
                g, block, energy, phi, f = self.gradient(x, blocks=kinds)
            # Inexact Newton (Eisenstat-Walker): solve loosely far from the solution.
            cg_tol = np.clip(0.1 * rel, s.cg_tolerance, 1e-2)
            running = rel > s.tolerance  # a design of a batch that has converged stays where it is
            r = self._zeros(wp.vec3d)
            wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[m.fixed, g], outputs=[r], device=m.device)
            p, its, _ = self._cg(x, r, block, s.cg_iterations, cg_tol, band=band, active=running)
            cg_total += its
            slope = _slopes(g, p)
            failed = (kinds == ContactBlock.EXACT) & running & ~(np.isfinite(slope) & (slope < 0.0))
            if failed.any():
                # K plus the exact blocks is not positive definite there yet: those designs
                # project again and solve once more, the others keep their step.
                exact_ok &= ~failed
                kinds = np.where(failed, ContactBlock.PROJECTED, kinds)
                block = self.gradient(x, blocks=kinds)[1]
                again, its, _ = self._cg(x, r, block, s.cg_iterations, cg_tol, band=band, active=failed)
                cg_total += its
                p = self.select_positions(failed, again, p)
                slope = np.where(failed, _slopes(g, p), slope)
            if self._neo_hookean:
                step = self._line_search(x, p, energy.numpy(), res, np.minimum(slope, 0.0), active=running)
            else:
                step = self._line_search_on_device(x, p, f, energy, res, np.minimum(slope, 0.0), active=running)
            if not step.numpy().any():
                break  # no step lowers the energy or the residual: stagnation, reported below
            x_new = self._zeros(wp.vec3d)
            wp.launch(pcg_kernels.axpy_kernel, dim=x.shape, inputs=[x, p, step], outputs=[x_new], device=m.device)
            x = x_new
        return x, newton, cg_total, None

    def _newton_on_device(self, x: wp.array, *, band: bool, summary: bool, climb: bool):
        """:meth:`_newton` of the linear model, its control on the device (:class:`DeviceNewton`)."""
        workspace = self._in_place_workspace()
        if self._device_newton is None:
            self._device_newton = DeviceNewton(self, workspace)
        x, newton, band_solves, cg, climbed, control, table = self._device_newton.solve(
            x, band=band and self.band is not None, summary=self._summary_table if summary else None, climb=climb
        )
        self._workspace.band_solves += band_solves
        self._controls.append(control.value)
        self._climbed += climbed
        return x, newton, cg, table

    def _climb(self, x: wp.array, *, band: bool):
        """The host loop's contact-weight ladder (:mod:`warpmask.sim.ladder`): the designs that
        start at rest (``x`` the rest shape) solve at each level's weights to its tolerance in
        turn; returns the positions, the Newton and PCG iterations."""
        d = self.model.design_count
        climbing = (x.numpy().reshape(d, -1) == self.rest.numpy().reshape(d, -1)).all(axis=1)
        if not climbing.any():
            return x, 0, 0
        self._climbed += int(climbing.sum())
        tolerance = ladder.level_tolerance(self.settings.tolerance)
        return self._at_weight_levels(x, climbing, ladder.FACTORS, band=band, tolerance=tolerance)

    def iterate_fixed(self, x: wp.array, *, requires_grad: bool = False, tape: wp.Tape | None = None) -> wp.array:
        """Exactly ``newton_iterations`` Newton steps from ``x`` (the fixed nodes stay where ``x``
        has them; see :meth:`pin`), each followed by the least energy among a fixed set of step
        lengths (1, 1/2, ..., the largest of those tied to round-off).  Nothing is read back to the
        host, so the whole solve can be recorded on a ``wp.Tape`` or captured in a CUDA graph
        (``wp.ScopedCapture``).  Returns the final positions.

        A swept shell whose band fits solves each step exactly with the band's factor
        (:class:`~warpmask.sim.band_tape.TapedBand`), its contact blocks on a fixed schedule:
        Gauss-Newton's for the first half of the steps (the skin's curvature far from the
        equilibrium can steer Newton into a worse local minimum), then the projected ones (with
        the curvature, fast near it).  The map is then smooth wherever the contact set and the
        chosen step lengths hold (full steps at the end), and its tape gradient tends to the
        equilibrium's as the steps converge.
        ``tape`` is the tape recording the solve (needed there with ``requires_grad``: the band
        solve records its own backward pass on it).  Otherwise each step is ``cg_iterations``
        iterations of the block-Jacobi PCG with Gauss-Newton contact blocks.  Full steps alone
        are no safe schedule: the penalty's Hessian jumps where a node touches the skin, and
        Newton's full steps can then cycle between two contact sets.
        """
        self._grad = requires_grad
        s = self.settings
        m = self.model
        dev = m.device
        band, kinds = None, None
        if self.band is not None:
            if requires_grad and tape is None:
                raise ValueError("a fixed-iteration band solve with requires_grad records on a tape: pass tape=")
            band = TapedBand(self, self.band)
            kinds = [
                wp.full(m.design_count, int(kind), dtype=wp.int32, device=dev)
                for kind in (ContactBlock.GAUSS_NEWTON, ContactBlock.PROJECTED)
            ]
        trial_steps = [0.0] + [0.5**k for k in range(FIXED_LINE_SEARCH_STEPS)]
        steps = wp.array(trial_steps, dtype=wp.float64, device=dev)
        # The trial positions' step arrays: only the Neo-Hookean model evaluates its trials one by one.
        constant = (
            [wp.full(m.design_count, a, dtype=wp.float64, device=dev) for a in trial_steps]
            if self._neo_hookean
            else None
        )
        scale = None
        for k in range(s.newton_iterations):
            blocks = None if kinds is None else kinds[int(2 * k >= s.newton_iterations)]
            g, block, energy, _, f = self.gradient(x, blocks=blocks)
            r = self._zeros(wp.vec3d)
            wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[m.fixed, g], outputs=[r], device=dev)
            if band is not None:
                p = band.solve(block, r, tape)
            else:
                fixed_k = self._elastic_hessian(fixed=True)
                p, _, scale = self._cg(x, r, block, s.cg_iterations, None, scale, hessian=fixed_k)
            # Line search on the device: the least energy among a fixed set of steps.
            if self._neo_hookean:
                table = self._trial_table_evaluated(x, p, energy, constant)
            else:
                table = self._trial_table(x, p, f, energy, steps)
            step = self._zeros(wp.float64, (m.design_count,))
            wp.launch(
                pcg_kernels.select_step_kernel,
                dim=m.design_count,
                inputs=[table, steps],
                outputs=[step],
                device=dev,
                record_tape=False,  # a choice among fixed steps: no derivative
            )
            x_new = self._zeros(wp.vec3d)
            wp.launch(pcg_kernels.axpy_kernel, dim=x.shape, inputs=[x, p, step], outputs=[x_new], device=dev)
            x = x_new
        return x

    def _trial_table(self, x: wp.array, p: wp.array, f: wp.array, energy: wp.array, steps: wp.array) -> wp.array:
        """(D, T) E(x + a_k p) [N mm] of the linear model at every step a_k of ``steps`` (slot 0:
        E(x)), in closed form but for the contact (``kernels/line_search.py``), ``f`` the
        non-contact forces [N] and ``energy`` E [N mm] at ``x``.  Off the tape: the energies only
        choose a step."""
        m = self.model
        dev = m.device
        force_dot_p, half_pkp, contact, _ = self._trial_parts(x, p, f, steps)
        table = wp.zeros(contact.shape, dtype=wp.float64, device=dev)
        wp.launch(
            line_search_kernels.trial_energy_kernel,
            dim=contact.shape,
            inputs=[steps, energy, force_dot_p, half_pkp, contact],
            outputs=[table],
            device=dev,
            record_tape=False,
        )
        return table

    def _trial_table_evaluated(self, x: wp.array, p: wp.array, energy: wp.array, constant: list) -> wp.array:
        """:meth:`_trial_table` by evaluating the energy at every trial (the Neo-Hookean model's
        energy has no closed form along the step); ``constant`` the (D,) step arrays."""
        m = self.model
        dev = m.device
        table = self._zeros(wp.float64, (m.design_count, len(constant)))
        wp.launch(pcg_kernels.store_energy_kernel, dim=m.design_count, inputs=[energy, 0], outputs=[table], device=dev)
        for k in range(1, len(constant)):
            trial = self._zeros(wp.vec3d)
            wp.launch(pcg_kernels.axpy_kernel, dim=x.shape, inputs=[x, p, constant[k]], outputs=[trial], device=dev)
            wp.launch(
                pcg_kernels.store_energy_kernel,
                dim=m.design_count,
                inputs=[self.gradient(trial)[2], k],
                outputs=[table],
                device=dev,
            )
        return table

    def _trial_parts(self, x: wp.array, p: wp.array, f: wp.array, steps: wp.array) -> tuple:
        """Along the step ``p`` from ``x`` (``f`` the non-contact forces [N] at ``x``), for the
        linear model's closed form: f . p [N mm], 1/2 p^T K p [N mm] (each (D,)), and at every
        step of ``steps`` (T,) the contact energy [N mm] and squared out-of-balance force [N^2]
        ((D, T)).  Launched off any recording tape: these only choose a step."""
        m = self.model
        dev = m.device
        minus_kp, half_pkp = self._minus_k(p, record_tape=False)
        force_dot_p = wp.zeros(m.design_count, dtype=wp.float64, device=dev)
        wp.launch(
            pcg_kernels.dot_kernel, dim=x.shape, inputs=[f, p], outputs=[force_dot_p], device=dev, record_tape=False
        )
        contact_energy = wp.zeros((m.design_count, steps.shape[0]), dtype=wp.float64, device=dev)
        residual_squared = wp.zeros_like(contact_energy)
        self.contact.trials(
            x, p, steps, f, minus_kp, energy=contact_energy, residual_squared=residual_squared, record_tape=False
        )
        return force_dot_p, half_pkp, contact_energy, residual_squared

    def _line_search_on_device(self, x, p, f, energy, r0: np.ndarray, slope: np.ndarray, *, active: np.ndarray):
        """:meth:`_line_search` for the linear model, every trial at once on the device
        (``kernels/line_search.py``): ``f`` the non-contact forces [N] and ``energy`` E [N mm] at
        ``x`` (device arrays).  Returns the step per design (D,) on the device, nothing read back."""
        m = self.model
        dev = m.device
        if self._trial_steps is None:  # 0 (the current positions), then 1, 1/2, ... (the trials)
            trials = np.concatenate([[0.0], 0.5 ** np.arange(self.settings.line_search_steps)])
            self._trial_steps = wp.array(trials, dtype=wp.float64, device=dev)
        steps = self._trial_steps
        force_dot_p, half_pkp, contact_energy, residual_squared = self._trial_parts(x, p, f, steps)
        step = wp.zeros(m.design_count, dtype=wp.float64, device=dev)
        host = lambda a, dtype=wp.float64: wp.array(np.asarray(a), dtype=dtype, device=dev)  # noqa: E731
        wp.launch(
            line_search_kernels.select_trial_kernel,
            dim=m.design_count,
            inputs=[
                steps,
                energy,
                force_dot_p,
                half_pkp,
                contact_energy,
                residual_squared,
                host(r0),
                host(slope),
                host(active.astype(np.int32), wp.int32),
            ],
            outputs=[step],
            device=dev,
        )
        return step

    def _line_search(self, x, p, e0: np.ndarray, r0: np.ndarray, slope: np.ndarray, *, active: np.ndarray) -> wp.array:
        """Backtracking: per ``active`` design the largest step 2^-k (k < line_search_steps) that
        meets Armijo's condition E(x + a p) <= E(x) + 1e-4 a ``slope`` (min(g.p, 0) per design);
        where none does (near the solution, where the energy no longer resolves the decrease),
        the largest that lowers the residual norm; else 0 (and 0 for the designs not active).
        """
        m = self.model
        trials = 0.5 ** np.arange(self.settings.line_search_steps)
        armijo = np.zeros(m.design_count)
        lower = np.zeros(m.design_count)
        for a in trials:
            trial = self._zeros(wp.vec3d)
            step = wp.full(m.design_count, a, dtype=wp.float64, device=m.device)
            wp.launch(pcg_kernels.axpy_kernel, dim=x.shape, inputs=[x, p, step], outputs=[trial], device=m.device)
            gt, _, energy, phi, ft = self.gradient(trial)
            e = energy.numpy()
            _, r, _ = self._residual(gt, phi, ft)
            finite = np.isfinite(e) & np.isfinite(r)
            armijo = np.where((armijo == 0) & finite & (e <= e0 + 1e-4 * a * slope), a, armijo)
            lower = np.where((lower == 0) & finite & (r < r0), a, lower)
            if np.all((armijo > 0) | ~active):
                break
        step = np.where(armijo > 0, armijo, lower)
        return wp.array(np.where(active, step, 0.0), dtype=wp.float64, device=m.device)

    def _residual(self, g: wp.array, phi: wp.array, f: wp.array):
        """Relative residual per design, with its parts (D,) each, in one read-back.

        ||f_free|| / ||f_contact|| (the out-of-balance force on the free nodes over the contact
        forces); where nothing touches, the reaction forces on the fixed nodes are the scale.
        """
        m = self.model
        parts = wp.zeros((m.design_count, 3), dtype=wp.float64, device=m.device)
        wp.launch(
            pcg_kernels.residual_parts_kernel,
            dim=g.shape,
            inputs=[m.fixed, self.contact.weights, g, phi, f],
            outputs=[parts],
            device=m.device,
        )
        return _relative_residual(parts.numpy())

    def fixed_report(self, x: wp.array, seconds: float) -> SolveReport:
        """The report of a fixed-iteration solve that ended at ``x``: its Newton steps, each a band
        solve or ``cg_iterations`` PCG iterations (:meth:`iterate_fixed`)."""
        s = self.settings
        band = self.band is not None
        report = self.report(x, s.newton_iterations, 0 if band else s.newton_iterations * s.cg_iterations, seconds)
        report.band_solves = s.newton_iterations if band else 0
        report.control = NewtonControl.FIXED.value
        return report

    def report(self, x: wp.array, newton: int, cg: int, seconds: float) -> SolveReport:
        """The residual, penetration and status of positions ``x`` (one read-back)."""
        return self._report_from(self._summary_table(x).numpy(), newton, cg, seconds)

    def _summary_table(self, x: wp.array) -> wp.array:
        """(D, 6) on the device: the residual's squared parts, the deepest phi [mm], a non-finite
        flag and the energy [N mm] at ``x`` (``kernels/newton_control.py``'s solve summary)."""
        m = self.model
        g, _, energy, phi, f = self.gradient(x)
        summary = wp.zeros((m.design_count, 6), dtype=wp.float64, device=m.device)
        wp.launch(
            control_kernels.solve_summary_kernel,
            dim=g.shape,
            inputs=[m.fixed, self.contact.weights, x, g, phi, f],
            outputs=[summary],
            device=m.device,
        )
        wp.launch(
            control_kernels.copy_column_kernel,
            dim=m.design_count,
            inputs=[energy, 5],
            outputs=[summary],
            device=m.device,
        )
        return summary

    def _report_from(self, table: np.ndarray, newton: int, cg: int, seconds: float) -> SolveReport:
        """The :class:`SolveReport` of a :meth:`_summary_table` read back to the host."""
        m = self.model
        rel, res, contact = _relative_residual(table[:, :3])
        status = []
        for d in range(m.design_count):
            if table[d, 4] > 0.0 or not np.isfinite(res[d]):
                status.append(SolveStatus.NON_FINITE)
            elif rel[d] > self.settings.tolerance:
                status.append(SolveStatus.NOT_CONVERGED)
            elif contact[d] == 0.0:
                status.append(SolveStatus.NO_CONTACT)
            else:
                status.append(SolveStatus.CONVERGED)
        return SolveReport(
            status=status,
            relative_residual=rel,
            residual_norm=res,
            contact_force_norm=contact,
            max_penetration=np.maximum(0.0, -table[:, 3]),
            newton_iterations=newton,
            cg_iterations=cg,
            time_s=seconds,
            energy=table[:, 5].copy(),
        )


def _relative_residual(squared_parts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The relative residual, the residual norm [N] and the contact force norm [N] per design from
    the squared parts (D, 3) of ``add_residual_parts`` (``kernels/pcg.py``): ||f_free|| over the
    contact forces, or over the reactions where nothing touches (the device loop's
    ``newton_control_kernel`` computes the same on the device)."""
    res, contact, reaction = np.sqrt(squared_parts).T
    scale = np.where(contact > 0.0, contact, reaction)
    rel = np.where(scale > 0.0, res / np.where(scale > 0.0, scale, 1.0), res)
    return rel, res, contact


def _slopes(g: wp.array, p: wp.array) -> np.ndarray:
    """g . p per design (D,): the energy's slope along the step (< 0: a descent direction)."""
    out = wp.zeros(g.shape[0], dtype=wp.float64, device=g.device)
    wp.launch(pcg_kernels.dot_kernel, dim=g.shape, inputs=[g, p], outputs=[out], device=g.device)
    return out.numpy()
