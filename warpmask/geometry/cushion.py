"""The design of a cushion: a swept surface (paper Sec. 3.2, Eq. 1-5), host-side data.

A :class:`CushionDesign` holds every design parameter:

* the trajectory q(t), a periodic cubic B-spline (Eq. 2): knots and control points [mm];
* the coronal-plane normal n (unit), pointing from the face toward the connector; the frame is
  r3 = P_n q' / |P_n q'|, r2 = n, r1 = r2 x r3 (Eq. 3), so r1 points outward (away from the mask
  opening) when the trajectory runs clockwise seen from +n;
* ``K`` key profiles at trajectory parameters ``key_t`` (Eq. 4-5), each of
  :data:`PROFILE_PARAM_COUNT` numbers ordered as :class:`ProfileParam`, interpolated along t by
  the periodic cubic spline through the keys.

Profile convention: u in [0, 1]; u = 0 is the wall end b2 on the connector (the fixed edge),
u = 0.5 the joint b0 (the contact ridge), u = 1 the free inner edge of the flap.  The wall half
is the paper's p^1 (Bezier b2^1, b1^1, b0), the flap half its p^2 (b0, b1^2, b2^2).  The joint
tangent t(theta) = (cos theta, sin theta) points from the flap toward the wall, so
b1_wall = b0 + l_wall t and b1_flap = b0 - l_flap t: the paper's Eq. 5 with theta measured on
the wall side (theta_paper = theta + pi), the convention of the paper's own code.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from warpmask.geometry.bspline import PeriodicKnots

DEFAULT_THICKNESS_MM = 3.0


class ShellGeometryError(ValueError):
    """The rest shell is invalid (inverted or degenerate tets, self-intersection)."""


class ProfileParam(IntEnum):
    """Columns of a key profile (lengths in mm, angle in rad)."""

    B0_X = 0
    B0_Y = 1
    THETA = 2
    WALL_LENGTH = 3
    FLAP_LENGTH = 4
    WALL_END_X = 5
    WALL_END_Y = 6
    FLAP_END_X = 7
    FLAP_END_Y = 8


PROFILE_PARAM_COUNT = len(ProfileParam)


@dataclass(kw_only=True)
class CushionDesign:
    """All design parameters of one swept-surface cushion.

    Attributes
    ----------
    knots : PeriodicKnots
        Knots of the trajectory B-spline (K control points).
    control_points : (K, 3) float
        Trajectory control points d_i [mm] (Eq. 2).
    key_t : (P,) float
        Trajectory parameters of the key profiles, strictly increasing in [0, 1).
    key_profiles : (P, 9) float
        Key profile parameters, columns ordered as :class:`ProfileParam` [mm, rad].
    normal : (3,) float
        Unit coronal-plane normal n (from the face toward the connector).
    thickness : float
        Shell thickness tau [mm].
    name : str
        A label (template name, file), for reports.
    frame_sweeps : dict
        Frame-relaxation sweeps by trajectory sample count n_t ({} : chosen where a shell is
        built).  An optimised design keeps the frames it was optimised with (paper Sec. 5.2), at
        the simulated and at the exported sampling.
    """

    knots: PeriodicKnots
    control_points: np.ndarray
    key_t: np.ndarray
    key_profiles: np.ndarray
    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    thickness: float = DEFAULT_THICKNESS_MM
    name: str = "cushion"
    frame_sweeps: dict = field(default_factory=dict)

    def sweeps_at(self, samples: int) -> int | None:
        """The frame-relaxation sweeps of this design's frames at ``samples`` trajectory samples
        (None where the design does not fix them)."""
        value = self.frame_sweeps.get(int(samples))
        return None if value is None else int(value)

    def __post_init__(self):
        self.control_points = np.asarray(self.control_points, dtype=np.float64)
        self.key_t = np.asarray(self.key_t, dtype=np.float64)
        self.key_profiles = np.asarray(self.key_profiles, dtype=np.float64)
        n = np.asarray(self.normal, dtype=np.float64)
        self.validate()
        self.normal = n / np.linalg.norm(n)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the offending parameter when the design is malformed."""
        k = self.knots.count
        if self.control_points.shape != (k, 3):
            raise ValueError(f"{self.name}: control_points must be ({k}, 3), got {self.control_points.shape}")
        p = self.key_t.size
        if p < 3 or self.key_profiles.shape != (p, PROFILE_PARAM_COUNT):
            raise ValueError(
                f"{self.name}: need >= 3 key profiles of {PROFILE_PARAM_COUNT} parameters matching key_t, "
                f"got key_t {self.key_t.shape} and key_profiles {self.key_profiles.shape}"
            )
        if not (np.all(np.diff(self.key_t) > 0.0) and self.key_t[0] >= 0.0 and self.key_t[-1] < 1.0):
            raise ValueError(f"{self.name}: key_t must increase strictly within [0, 1)")
        for label, arr in (("control_points", self.control_points), ("key_profiles", self.key_profiles)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{self.name}: {label} contains NaN or inf")
        lengths = self.key_profiles[:, [ProfileParam.WALL_LENGTH, ProfileParam.FLAP_LENGTH]]
        if np.any(lengths <= 0.0):
            raise ValueError(f"{self.name}: profile tangent lengths l_wall, l_flap must be positive [mm]")
        if not self.thickness > 0.0:
            raise ValueError(f"{self.name}: thickness must be positive [mm], got {self.thickness}")
        if np.linalg.norm(self.normal) < 1e-9:
            raise ValueError(f"{self.name}: the coronal normal must be a non-zero vector")

    def copy(self, **changes) -> "CushionDesign":
        """A deep copy, with ``changes`` applied (as :func:`dataclasses.replace`)."""
        base = replace(
            self,
            control_points=self.control_points.copy(),
            key_t=self.key_t.copy(),
            key_profiles=self.key_profiles.copy(),
            normal=self.normal.copy(),
            frame_sweeps=dict(self.frame_sweeps),
        )
        return replace(base, **changes) if changes else base

    def trajectory(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        """q(t) or its derivative at parameters ``t`` -> (S, 3) [mm]."""
        return self.knots.evaluate(self.control_points, t, derivative)

    def to_mapping(self) -> dict:
        """JSON-ready dict (reloadable with :meth:`from_mapping`)."""
        return {
            "name": self.name,
            "knots": self.knots.tau.tolist(),
            "control_points_mm": self.control_points.tolist(),
            "key_t": self.key_t.tolist(),
            "key_profile_columns": [p.name.lower() for p in ProfileParam],
            "key_profiles": self.key_profiles.tolist(),
            "normal": self.normal.tolist(),
            "thickness_mm": float(self.thickness),
            "frame_sweeps": {str(k): int(v) for k, v in self.frame_sweeps.items()},
        }

    @classmethod
    def from_mapping(cls, data: dict) -> "CushionDesign":
        """Inverse of :meth:`to_mapping`."""
        columns = data.get("key_profile_columns", [p.name.lower() for p in ProfileParam])
        if columns != [p.name.lower() for p in ProfileParam]:
            raise ValueError(f"unknown key profile columns {columns}")
        return cls(
            knots=PeriodicKnots(np.asarray(data["knots"])),
            control_points=np.asarray(data["control_points_mm"]),
            key_t=np.asarray(data["key_t"]),
            key_profiles=np.asarray(data["key_profiles"]),
            normal=np.asarray(data["normal"]),
            thickness=float(data["thickness_mm"]),
            name=str(data.get("name", "cushion")),
            frame_sweeps={int(k): int(v) for k, v in (data.get("frame_sweeps") or {}).items()},
        )


def coronal_frames(
    knots, control_points: np.ndarray, t: np.ndarray, normal: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Trajectory points q(t) (S, 3) [mm] and the outward unit r1 = n x r3 (S, 3) of the profile
    planes at ``t``, with r3 the trajectory's tangent projected on the coronal plane (Eq. 3,
    unrelaxed frames)."""
    n = np.asarray(normal, dtype=np.float64)
    q = knots.evaluate(control_points, t)
    dq = knots.evaluate(control_points, t, 1)
    dq -= (dq @ n)[:, None] * n
    return q, np.cross(n[None, :], dq / np.linalg.norm(dq, axis=1, keepdims=True))


def profile_points(params: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Host reference of the profile curve: params (9,) and u (S,) -> 2-D points (S, 2) [mm].

    The same formula as the device function ``profile_eval`` (used by fits and tests).
    """
    prm = np.asarray(params, dtype=np.float64)
    u = np.atleast_1d(np.asarray(u, dtype=np.float64))
    b0 = prm[[ProfileParam.B0_X, ProfileParam.B0_Y]]
    tangent = np.array([np.cos(prm[ProfileParam.THETA]), np.sin(prm[ProfileParam.THETA])])
    wall_end = prm[[ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]]
    flap_end = prm[[ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]]
    wall_mid = b0 + prm[ProfileParam.WALL_LENGTH] * tangent
    flap_mid = b0 - prm[ProfileParam.FLAP_LENGTH] * tangent
    s_wall = np.clip(2.0 * u, 0.0, 1.0)[:, None]
    s_flap = np.clip(2.0 * u - 1.0, 0.0, 1.0)[:, None]
    wall = (1 - s_wall) ** 2 * wall_end + 2 * s_wall * (1 - s_wall) * wall_mid + s_wall**2 * b0
    flap = (1 - s_flap) ** 2 * b0 + 2 * s_flap * (1 - s_flap) * flap_mid + s_flap**2 * flap_end
    return np.where((u <= 0.5)[:, None], wall, flap)
