"""Host launcher of the swept-surface kernels: design parameters -> shell nodes (Eq. 1-6).

:class:`SweptSurface` is built once for a sampling (u_i, t_j, h_k) and a design topology (the
trajectory knots and the key parameters); :meth:`SweptSurface.evaluate` then maps batched design
arrays to node positions with Warp launches only, so the map is differentiable on a ``wp.Tape``
with respect to the trajectory control points and every key-profile parameter.

Frame relaxation (the paper's remedy for self-intersection at high trajectory curvature) smooths
the frame tangents for a per-design number of sweeps, chosen on the host by
:meth:`SweptSurface.relaxation_sweeps` as the fewest sweeps after which no two profile planes'
footprints cross.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpmask.geometry.bspline import PeriodicKnots, periodic_interpolation_matrix
from warpmask.geometry.cushion import PROFILE_PARAM_COUNT, CushionDesign, ShellGeometryError
from warpmask.kernels import sweep as sweep_kernels

MAX_RELAX_SWEEPS = 2000


@dataclass(kw_only=True, frozen=True)
class ShellResolution:
    """Samples of the shell parametrisation (paper Sec. 4.1: n_u = 11, n_t = 50, n_h = 2).

    ``n_u`` must be odd so the profile joint u = 0.5 (the contact ridge) is a node row; ``n_t``
    must be even so the alternating 5-tet split closes conformingly around the periodic t.
    """

    n_u: int = 11
    n_t: int = 50
    n_h: int = 2

    def __post_init__(self):
        if self.n_u < 3 or self.n_u % 2 == 0:
            raise ValueError(f"n_u must be odd and >= 3 (the joint u = 0.5 is sampled), got {self.n_u}")
        if self.n_t < 6 or self.n_t % 2:
            raise ValueError(f"n_t must be even and >= 6 (periodic alternating tets), got {self.n_t}")
        if self.n_h < 2:
            raise ValueError(f"n_h must be >= 2 (both shell faces are sampled), got {self.n_h}")

    @property
    def node_count(self) -> int:
        return self.n_u * self.n_t * self.n_h

    def u_values(self) -> np.ndarray:
        """Profile parameters u_i, (n_u,), end points included."""
        return np.linspace(0.0, 1.0, self.n_u)

    def t_values(self) -> np.ndarray:
        """Trajectory parameters t_j = j / n_t, (n_t,) (periodic: t = 1 is t = 0)."""
        return np.arange(self.n_t) / self.n_t

    def node_index(self, i, j, k):
        """Node id of sample (u_i, t_j, h_k): (k n_t + j) n_u + i."""
        return (np.asarray(k) * self.n_t + np.asarray(j)) * self.n_u + np.asarray(i)


#: Sampling of exported surfaces (the paper's code writes 300 x 51 samples).
EXPORT_RESOLUTION = ShellResolution(n_u=51, n_t=300, n_h=2)


@dataclass
class SweepOutput:
    """Arrays of one evaluation (leading axis: design)."""

    nodes: wp.array  # (D, N) vec3d [mm]
    surface_normals: wp.array  # (D, N) vec3d, unit
    positions: wp.array  # (D, n_t) vec3d, q(t_j) [mm]
    tangents: wp.array  # (D, n_t) vec3d, relaxed r3(t_j)
    sample_profiles: wp.array  # (D, n_t, 9) profile parameters at t_j


class SweptSurface:
    """Evaluator of shell nodes for designs sharing knots, key parameters, sampling and thickness.

    Parameters
    ----------
    knots : PeriodicKnots
        Trajectory knots (K control points).
    key_t : (P,) float
        Key profile parameters.
    resolution : ShellResolution
        Samples (n_u, n_t, n_h).
    thickness : float
        Shell thickness tau [mm]; h_k = tau k / (n_h - 1).
    normal : (3,) float
        Unit coronal normal n.
    device : str
        Warp device.
    """

    def __init__(
        self, *, knots: PeriodicKnots, key_t, resolution: ShellResolution, thickness: float, normal, device=None
    ):
        self.knots = knots
        self.key_t = np.asarray(key_t, dtype=np.float64)
        self.resolution = resolution
        self.thickness = float(thickness)
        self.normal = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
        self.device = wp.get_device(device)
        t = resolution.t_values()
        index, w, dw, _ = knots.basis(t)
        with wp.ScopedDevice(self.device):
            self.basis_index = wp.array(index, dtype=wp.int32)
            self.basis_value = wp.array(w, dtype=wp.float64)
            self.basis_derivative = wp.array(dw, dtype=wp.float64)
            self.interp_weights = wp.array(periodic_interpolation_matrix(self.key_t, t), dtype=wp.float64)
            self.u_values = wp.array(resolution.u_values(), dtype=wp.float64)
            self.h_values = wp.array(np.linspace(0.0, self.thickness, resolution.n_h), dtype=wp.float64)
        self._normal_vec = wp.vec3d(*self.normal)

    @classmethod
    def for_design(cls, design: CushionDesign, resolution: ShellResolution, device=None) -> "SweptSurface":
        return cls(
            knots=design.knots,
            key_t=design.key_t,
            resolution=resolution,
            thickness=design.thickness,
            normal=design.normal,
            device=device,
        )

    def design_arrays(self, designs: list[CushionDesign], *, requires_grad: bool = False):
        """Device arrays (control points (D, K) vec3d, key profiles (D, P, 9)) of compatible designs."""
        for d in designs:
            if d.knots.count != self.knots.count or not np.allclose(d.knots.tau, self.knots.tau):
                raise ValueError(f"{d.name}: trajectory knots differ from this evaluator's")
            if not np.allclose(d.key_t, self.key_t):
                raise ValueError(f"{d.name}: key profile parameters differ from this evaluator's")
            if not np.isclose(d.thickness, self.thickness) or not np.allclose(d.normal, self.normal):
                raise ValueError(f"{d.name}: thickness or coronal normal differ from this evaluator's")
        cp = np.stack([d.control_points for d in designs])
        kp = np.stack([d.key_profiles for d in designs])
        with wp.ScopedDevice(self.device):
            return (
                wp.array(cp, dtype=wp.vec3d, requires_grad=requires_grad),
                wp.array(kp, dtype=wp.float64, requires_grad=requires_grad),
            )

    def evaluate(
        self, control_points: wp.array, key_profiles: wp.array, sweep_count: np.ndarray, *, requires_grad: bool = False
    ) -> SweepOutput:
        """Shell nodes of a batch of designs.

        Parameters
        ----------
        control_points : wp.array2d(vec3d), (D, K)
            Trajectory control points [mm].
        key_profiles : wp.array3d(float64), (D, P, 9)
            Key profile parameters [mm, rad].
        sweep_count : (D,) int
            Frame-relaxation sweeps per design (see :meth:`relaxation_sweeps`).
        requires_grad : bool
            Allocate gradient buffers on the intermediate and output arrays (for a tape).
        """
        res = self.resolution
        d_count = control_points.shape[0]
        if key_profiles.shape[0] != d_count or key_profiles.shape[2] != PROFILE_PARAM_COUNT:
            raise ValueError(f"key_profiles must be ({d_count}, P, {PROFILE_PARAM_COUNT}), got {key_profiles.shape}")
        sweeps = np.asarray(sweep_count, dtype=np.int32).reshape(d_count)
        dev = self.device
        kw = dict(device=dev, requires_grad=requires_grad)
        positions = wp.empty((d_count, res.n_t), dtype=wp.vec3d, **kw)
        tangents = wp.empty((d_count, res.n_t), dtype=wp.vec3d, **kw)
        wp.launch(
            sweep_kernels.trajectory_kernel,
            dim=(d_count, res.n_t),
            inputs=[control_points, self.basis_index, self.basis_value, self.basis_derivative, self._normal_vec],
            outputs=[positions, tangents],
            device=dev,
        )
        sweep_array = wp.array(sweeps, dtype=wp.int32, device=dev)
        # On a tape every sweep needs an output of its own; off it two buffers take turns.
        spare = None if requires_grad else wp.empty((d_count, res.n_t), dtype=wp.vec3d, device=dev)
        for s in range(int(sweeps.max(initial=0))):
            relaxed = wp.empty((d_count, res.n_t), dtype=wp.vec3d, **kw) if spare is None else spare
            wp.launch(
                sweep_kernels.relax_tangents_kernel,
                dim=(d_count, res.n_t),
                inputs=[tangents, s, sweep_array],
                outputs=[relaxed],
                device=dev,
            )
            if spare is not None:
                spare = tangents
            tangents = relaxed
        samples = wp.empty((d_count, res.n_t, PROFILE_PARAM_COUNT), dtype=wp.float64, **kw)
        wp.launch(
            sweep_kernels.interpolate_profiles_kernel,
            dim=(d_count, res.n_t, PROFILE_PARAM_COUNT),
            inputs=[key_profiles, self.interp_weights],
            outputs=[samples],
            device=dev,
        )
        nodes = wp.empty((d_count, res.node_count), dtype=wp.vec3d, **kw)
        normals = wp.empty((d_count, res.node_count), dtype=wp.vec3d, **kw)
        wp.launch(
            sweep_kernels.shell_nodes_kernel,
            dim=(d_count, res.node_count),
            inputs=[positions, tangents, samples, self.u_values, self.h_values, self._normal_vec],
            outputs=[nodes, normals],
            device=dev,
        )
        return SweepOutput(
            nodes=nodes, surface_normals=normals, positions=positions, tangents=tangents, sample_profiles=samples
        )

    def evaluate_design(self, design: CushionDesign, sweeps: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Nodes (N, 3) [mm], unit surface normals (N, 3) and the sweeps used, for one design.

        ``sweeps=None`` chooses the relaxation with :meth:`relaxation_sweeps`.
        """
        if sweeps is None:
            sweeps = self.relaxation_sweeps(design)
        cp, kp = self.design_arrays([design])
        out = self.evaluate(cp, kp, np.array([sweeps]))
        return out.nodes.numpy()[0].astype(np.float64), out.surface_normals.numpy()[0].astype(np.float64), sweeps

    def relaxation_sweeps(self, design: CushionDesign, tets: np.ndarray | None = None) -> int:
        """A small number of frame-relaxation sweeps after which no two profile footprints cross
        and, given the shell's ``tets`` (M, 4), preferably no rest tet is inverted or flat.

        Found by doubling and then bisection; the crossing count is not always monotone in the
        sweep count, so the result is crossing-free but not always the least such count.  Tets
        that stay inverted however the frames are relaxed (a profile bent tighter than the
        thickness) are left to :func:`warpmask.geometry.tetmesh.checked_topology` to report.

        Raises :class:`ShellGeometryError` when even :data:`MAX_RELAX_SWEEPS` sweeps leave
        crossing footprints (the trajectory is too curved for the profile widths).
        """
        cp, kp = self.design_arrays([design])

        def nodes_at(s: int):
            out = self.evaluate(cp, kp, np.array([s]))
            return out.nodes.numpy()[0].astype(np.float64), out.tangents.numpy()[0]

        def crossing(s: int) -> bool:
            nodes, tangents = nodes_at(s)
            return footprint_crossings(nodes, tangents, self.resolution, self.normal) > 0

        def valid(s: int) -> bool:
            return not crossing(s) and (tets is None or _one_signed(nodes_at(s)[0], tets))

        sweeps = _first_sweeps(crossing, design.name)
        if valid(sweeps):
            return sweeps
        s = max(sweeps, 1)
        while s <= MAX_RELAX_SWEEPS:
            if valid(s):
                return s
            s *= 2
        return sweeps


def _first_sweeps(crossing, name: str) -> int:
    """Doubling then bisection for a sweep count s with ``crossing(s)`` False."""
    if not crossing(0):
        return 0
    lo, hi = 0, 1
    while crossing(hi):
        lo, hi = hi, hi * 2
        if hi > MAX_RELAX_SWEEPS:
            if crossing(MAX_RELAX_SWEEPS):
                raise ShellGeometryError(
                    f"{name}: profile planes still cross after {MAX_RELAX_SWEEPS} frame-relaxation "
                    "sweeps; the trajectory is too curved for the profile widths (smooth the trajectory "
                    "or shorten the flap)"
                )
            hi = MAX_RELAX_SWEEPS
            break
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if crossing(mid) else (lo, mid)
    return hi


def footprint_crossings(
    nodes: np.ndarray, tangents: np.ndarray, resolution: ShellResolution, normal: np.ndarray
) -> int:
    """Number of pairs of profiles whose footprints on the coronal plane cross.

    Every profile j lies in the plane through q(t_j) spanned by r1_j and n, so its projection on
    the coronal plane is a segment along r1_j; two crossing segments mean the swept shell
    intersects itself (or its frames fold), the condition frame relaxation removes.

    Parameters
    ----------
    nodes : (N, 3) float
        Shell nodes [mm], node id (k n_t + j) n_u + i.
    tangents : (n_t, 3) float
        Frame tangents r3(t_j).
    """
    res = resolution
    n = np.asarray(normal, dtype=np.float64)
    pts = nodes.reshape(res.n_h, res.n_t, res.n_u, 3).transpose(1, 0, 2, 3).reshape(res.n_t, -1, 3)
    r1 = np.cross(n[None, :], tangents)
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    # 2-D coordinates on the coronal plane.
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    origin = pts.mean(axis=1)
    s = np.einsum("jpc,jc->jp", pts - origin[:, None, :], r1)
    a3 = origin + s.min(axis=1)[:, None] * r1
    b3 = origin + s.max(axis=1)[:, None] * r1
    a = np.stack([a3 @ e1, a3 @ e2], axis=1)
    b = np.stack([b3 @ e1, b3 @ e2], axis=1)

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    A, B = a[:, None, :], b[:, None, :]
    C, D = a[None, :, :], b[None, :, :]
    hit = (orient(A, B, C) * orient(A, B, D) < 0.0) & (orient(C, D, A) * orient(C, D, B) < 0.0)
    return int(np.triu(hit, k=1).sum())


def _one_signed(nodes: np.ndarray, tets: np.ndarray, min_fraction: float = 1e-6) -> bool:
    """Whether every tet has a volume of the same sign and above ``min_fraction`` of the mean."""
    x = nodes[tets]
    vol = np.einsum("mi,mi->m", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))
    vol = vol if np.sum(vol < 0) <= vol.size // 2 else -vol
    return bool(vol.min() > min_fraction * np.mean(np.abs(vol)))
