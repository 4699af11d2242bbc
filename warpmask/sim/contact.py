"""The penalty contact between the cushions and their faces (paper Eq. 9), on a Warp device.

C(x) = sum_{free i} w_i min(phi(x_i), 0)^2 [N mm], with w_i the contact weight of node i [N/mm]
(the solver's penalty everywhere, or a soft-tissue layer's) and phi the contact distance [mm]:
the face's exact signed distance (:mod:`warpmask.face.distance`) sampled on a regular grid around
the rest nodes near the skin and interpolated tricubically (:mod:`warpmask.kernels.contact`).

:class:`Contact` is built once per solver: it samples one grid per face and holds the per-node
weights; :meth:`Contact.evaluate` writes every node's contact gradient, Newton block (a
:class:`ContactBlock` per design) and phi and adds the contact energy per design, with launches
only (no read-back), so a solve can be recorded on a ``wp.Tape`` or captured in a graph.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
import warp as wp

from warpmask.kernels import contact as contact_kernels
from warpmask.kernels import line_search as line_search_kernels
from warpmask.sim.skin_samples import exact_band, exact_distance_for, lattice_box, skin_samples


class ContactBlock(IntEnum):
    """The contact block of a Newton step, per design (the values the kernels branch on)."""

    GAUSS_NEWTON = contact_kernels.BLOCK_GAUSS_NEWTON  # 2 w_c n n^T
    PROJECTED = contact_kernels.BLOCK_PROJECTED  # the positive semi-definite part of 2 w_c (n n^T + phi Hess phi)
    EXACT = contact_kernels.BLOCK_EXACT  # 2 w_c (n n^T + phi Hess phi)


class Contact:
    """The contact field of every face of a model and the per-node contact weights.

    Parameters
    ----------
    model
        The :class:`~warpmask.sim.model.Model` (its faces, rest shells and fixed nodes).
    settings
        The solver's settings: ``grid_spacing``, ``grid_band``, ``grid_margin`` and
        ``grid_exact_distance`` [mm] place and sample the grids, ``contact_weight`` [N/mm] is the
        default weight, ``activation_margin`` and ``max_distance`` [mm] go to the kernels.
    """

    def __init__(self, model, settings):
        self.model = model
        self.settings = settings
        if not settings.grid_exact_distance > 0.0:
            raise ValueError(
                f"grid_exact_distance = {settings.grid_exact_distance} mm: it must be > 0 "
                "(inf: exact samples everywhere)"
            )
        dev = model.device
        rest = model.rest.numpy()
        self.grids = []
        self.exact_distances = []  # per face [mm]: the grid's samples are exact this near the skin
        for f, query in enumerate(model.faces):
            nodes = rest[model.design_face == f].reshape(-1, 3)
            if nodes.size:
                # Only nodes within grid_band of the skin at rest can touch it during the fit.
                phi, _, _ = query.signed_distance(nodes, max_dist=2.0 * settings.grid_band)
                near = nodes[np.abs(phi) < settings.grid_band]
                depth = max(0.0, -float(phi.min()))
                nodes = near if near.size else nodes[:1]
                lo, hi = nodes.min(axis=0) - settings.grid_margin, nodes.max(axis=0) + settings.grid_margin
            else:
                lo = hi = np.zeros(3)
                depth = 0.0
            exact = exact_distance_for(depth, settings.grid_exact_distance)
            self.exact_distances.append(exact)
            self.grids.append(_skin_grid(query, lo, hi, settings.grid_spacing, exact))
        self.grid_array = wp.array([g for g, _ in self.grids], dtype=contact_kernels.SkinGrid, device=dev)
        self.design_face = wp.array(model.design_face.astype(np.int32), dtype=wp.int32, device=dev)
        self.set_weights(None)

    def set_weights(self, weights: np.ndarray | None) -> None:
        """Per-node contact weights w_i ((D, N) [N/mm]; None: the settings' ``contact_weight`` on
        every node), e.g. a soft-tissue layer's (:mod:`warpmask.therapy.tissue`)."""
        m = self.model
        shape = (m.design_count, m.node_count)
        w = np.full(shape, self.settings.contact_weight) if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != shape or not np.isfinite(w).all() or (w <= 0.0).any():
            raise ValueError(
                f"contact weights must be ({m.design_count}, {m.node_count}) finite positive numbers [N/mm]"
            )
        self.weights_host = w
        self.weights = wp.array(w, dtype=wp.float64, device=m.device)

    def _field(self) -> list:
        """The leading model inputs of every contact kernel: the skin grids, each design's face, the
        fixed nodes and the per-node weights (the current ones: :meth:`set_weights` replaces them)."""
        return [self.grid_array, self.design_face, self.model.fixed, self.weights]

    def evaluate(
        self, x: wp.array, kinds: wp.array, *, gradient: wp.array, block: wp.array, energy: wp.array, phi: wp.array
    ) -> None:
        """Write the contact gradient [N], Newton block [N/mm] (``kinds`` (D,) int32: a
        :class:`ContactBlock` per design) and phi [mm] of every node at ``x`` ((D, N) vec3d [mm]),
        and add the contact energy [N mm] into ``energy`` (D,)."""
        m = self.model
        s = self.settings
        wp.launch(
            contact_kernels.contact_kernel,
            dim=gradient.shape,
            inputs=[*self._field(), wp.float64(s.activation_margin), wp.float64(s.max_distance), kinds, x],
            outputs=[gradient, block, energy, phi],
            device=m.device,
        )

    def trials(
        self,
        x: wp.array,
        p: wp.array,
        steps: wp.array,
        force: wp.array,
        minus_kp: wp.array,
        *,
        energy: wp.array,
        residual_squared: wp.array,
        first: int = 0,
        count: int | None = None,
        record_tape: bool = True,
    ) -> None:
        """At x + a_k p for every trial step a_k of ``steps`` (T,): add the contact energy [N mm]
        into ``energy`` (D, T) and the squared out-of-balance force [N^2] into
        ``residual_squared`` (D, T), the non-contact forces along the step being ``force`` +
        a_k ``minus_kp`` (``kernels/line_search.py``): the ``count`` trials from slot ``first``
        (all of them by default).  ``record_tape`` off: not on a tape recording (a choice of step,
        which has no derivative)."""
        m = self.model
        wp.launch(
            line_search_kernels.trial_contact_kernel,
            dim=(m.design_count, steps.shape[0] - first if count is None else count, m.node_count),
            inputs=[*self._field(), wp.float64(self.settings.max_distance), steps, first, x, p, force, minus_kp],
            outputs=[energy, residual_squared],
            device=m.device,
            record_tape=record_tape,
        )

    def as_solved(self, design: int = 0) -> dict:
        """The field and weights one design was solved with, as NumPy arrays named as in
        ``fit.npz`` (``contact_weights``, ``contact_grid``, ``contact_grid_origin``,
        ``contact_grid_spacing``, ``contact_grid_exact_mm``, ``contact_rim_value``)."""
        face = int(self.design_face.numpy()[design])
        grid, values = self.grids[face]
        spacing = 1.0 / float(grid.inv_h)
        return {
            "contact_weights": self.weights_host[design].copy(),
            "contact_grid": values.numpy().copy(),
            "contact_grid_origin": np.array(grid.origin, dtype=np.float64),
            "contact_grid_spacing": np.float64(spacing),
            "contact_grid_exact_mm": np.float64(exact_band(self.exact_distances[face], spacing)),
            "contact_rim_value": np.float64(float(contact_kernels.RIM_VALUE)),
        }

    def hessian(self, x: wp.array, *, block: wp.array) -> None:
        """Write the exact contact Hessian blocks at ``x`` into ``block`` ((D, N) mat33d [N/mm])."""
        m = self.model
        wp.launch(
            contact_kernels.contact_hessian_kernel,
            dim=block.shape,
            inputs=[*self._field(), wp.float64(self.settings.max_distance), x],
            outputs=[block],
            device=m.device,
        )

    def distance(self, points: np.ndarray, face: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The contact distance phi (P,) [mm] and its gradient (P, 3) at points (P, 3) [mm]."""
        dev = self.model.device
        x = wp.array(np.asarray(points, dtype=np.float64), dtype=wp.vec3d, device=dev)
        phi = wp.empty(x.shape[0], dtype=wp.float64, device=dev)
        grad = wp.empty(x.shape[0], dtype=wp.vec3d, device=dev)
        wp.launch(
            contact_kernels.grid_distance_kernel,
            dim=x.shape[0],
            inputs=[self.grids[face][0], wp.float64(self.settings.max_distance), x],
            outputs=[phi, grad],
            device=dev,
        )
        return phi.numpy(), grad.numpy()


def _skin_grid(query, lo: np.ndarray, hi: np.ndarray, spacing: float, exact_distance: float):
    """The signed distance to ``query``'s face on a grid covering [lo, hi] (plus the stencil's
    pad), its interpolant exact-sampled within ``exact_distance`` [mm] of the skin.

    The samples sit on the face's lattice h Z^3, wherever the box lies: every solver on one face
    (a fit, a design step, a re-evaluation) then interpolates the same samples, taken once
    (:mod:`warpmask.sim.skin_samples`).
    """
    first, count = lattice_box(lo, hi, spacing)
    values = skin_samples(query, first, count, spacing, exact_distance)
    grid = contact_kernels.SkinGrid()
    grid.values = values
    grid.origin = wp.vec3d(*(first * spacing).astype(np.float64))
    grid.inv_h = wp.float64(1.0 / spacing)
    return grid, values
