"""Periodic cubic B-splines and periodic cubic spline interpolation (host side, NumPy).

Two closed-curve tools of the swept surface (paper Eq. 2 and the key-profile interpolation):

* :class:`PeriodicKnots` — a periodic cubic B-spline space of ``K`` control points on the period
  ``[0, 1)``, with simple (multiplicity 1) knots, uniform by default.  :meth:`PeriodicKnots.basis`
  tabulates, for given parameters, the four non-zero basis functions and their first and second
  derivatives; the device gathers control points with these weights, so every evaluation is
  linear in the control points and differentiable on a Warp tape.
* :func:`periodic_interpolation_matrix` — the weights of the C2 periodic cubic spline that
  interpolates values given at key parameters, evaluated at other parameters
  (``values_at_samples = W @ values_at_keys``).

Parameters live in ``[0, 1)`` and wrap periodically.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEGREE = 3


def _wrap(t: np.ndarray) -> np.ndarray:
    return np.mod(np.asarray(t, dtype=np.float64), 1.0)


@dataclass(frozen=True)
class PeriodicKnots:
    """Simple knots ``tau_0 < ... < tau_{K-1}`` of a periodic cubic B-spline on the period [0, 1).

    Control point ``c_j`` multiplies the B-spline whose support starts at knot ``j`` of the
    extended knot vector ``y_m = tau_{(m-4) mod K} + floor((m-4)/K)``; on the span
    ``[y_I, y_{I+1})`` the control points ``I-3 .. I`` (mod K) are active.  This is the layout of
    the paper's code (``all_knots_`` there is this ``y`` for ``m = 0 .. K+7``).
    """

    tau: np.ndarray

    def __post_init__(self):
        tau = np.asarray(self.tau, dtype=np.float64)
        if tau.ndim != 1 or tau.size < 4:
            raise ValueError(f"a periodic cubic B-spline needs at least 4 knots, got shape {tau.shape}")
        if not np.all(np.diff(tau) > 0.0) or tau[-1] - tau[0] >= 1.0:
            raise ValueError("periodic knots must increase strictly and span less than one period")
        object.__setattr__(self, "tau", tau)

    @classmethod
    def uniform(cls, count: int) -> "PeriodicKnots":
        """``count`` uniformly spaced knots ``j / count``."""
        return cls(np.arange(count, dtype=np.float64) / count)

    @property
    def count(self) -> int:
        """Number of independent control points ``K``."""
        return int(self.tau.size)

    def extended(self) -> np.ndarray:
        """Extended knot vector ``y_0 .. y_{K+7}`` (4 knots of padding on each side)."""
        k = self.count
        m = np.arange(k + 8) - 4
        return self.tau[np.mod(m, k)] + np.floor_divide(m, k)

    def basis(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Non-zero basis functions at parameters ``t``.

        Returns
        -------
        index : (S, 4) int32
            Control point indices (mod K) of the four active basis functions.
        w, dw, ddw : (S, 4) float64
            Basis values and their first and second derivatives with respect to ``t``.
        """
        k = self.count
        y = self.extended()
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        # Shift t into [y_4, y_4 + 1) = [tau_0, tau_0 + 1) so the span search needs no wrap.
        tt = self.tau[0] + np.mod(t - self.tau[0], 1.0)
        span = np.searchsorted(y, tt, side="right") - 1
        span = np.clip(span, 4, k + 3)
        s = t.size
        w = np.zeros((s, 4))
        dw = np.zeros((s, 4))
        ddw = np.zeros((s, 4))
        for n in range(s):
            w[n], dw[n], ddw[n] = _cubic_basis_derivatives(y, int(span[n]), tt[n])
        index = np.mod(span[:, None] - 3 + np.arange(4)[None, :], k).astype(np.int32)
        return index, w, dw, ddw

    def matrix(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        """Dense (S, K) collocation matrix of the basis (or a derivative) at ``t``."""
        index, w, dw, ddw = self.basis(t)
        vals = (w, dw, ddw)[derivative]
        out = np.zeros((index.shape[0], self.count))
        np.add.at(out, (np.repeat(np.arange(index.shape[0]), 4), index.ravel()), vals.ravel())
        return out

    def evaluate(self, control_points: np.ndarray, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        """Curve (or derivative) at ``t``: control points (K, D) -> values (S, D)."""
        return self.matrix(t, derivative) @ np.asarray(control_points, dtype=np.float64)

    def fit(self, t: np.ndarray, points: np.ndarray, *, smoothing: float = 0.0) -> np.ndarray:
        """Least-squares control points (K, D) of a curve through ``points`` (S, D) at ``t``.

        ``smoothing`` weights the integral of the squared second derivative (sampled), which
        keeps the fit well posed where data is sparse.
        """
        a = self.matrix(t)
        rhs = np.asarray(points, dtype=np.float64)
        if smoothing > 0.0:
            ts = (np.arange(8 * self.count) + 0.5) / (8 * self.count)
            d2 = self.matrix(ts, 2) * np.sqrt(smoothing / ts.size)
            a = np.vstack([a, d2])
            rhs = np.vstack([rhs, np.zeros((d2.shape[0], rhs.shape[1]))])
        sol, *_ = np.linalg.lstsq(a, rhs, rcond=None)
        return sol


def _cubic_basis_derivatives(y: np.ndarray, span: int, t: float):
    """Values and first two derivatives of the 4 cubic B-splines active on ``[y_span, y_span+1)``.

    The standard triangular (Cox-de Boor) table of degree 0..3, with derivatives from the
    lower-degree rows (The NURBS Book, algorithm A2.3).
    """
    p = DEGREE
    ndu = np.zeros((p + 1, p + 1))
    left = np.zeros(p + 1)
    right = np.zeros(p + 1)
    ndu[0, 0] = 1.0
    for j in range(1, p + 1):
        left[j] = t - y[span + 1 - j]
        right[j] = y[span + j] - t
        saved = 0.0
        for r in range(j):
            ndu[j, r] = right[r + 1] + left[j - r]
            temp = ndu[r, j - 1] / ndu[j, r]
            ndu[r, j] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        ndu[j, j] = saved
    ders = np.zeros((3, p + 1))
    ders[0] = ndu[:, p]
    a = np.zeros((2, p + 1))
    for r in range(p + 1):
        s1, s2 = 0, 1
        a[0, 0] = 1.0
        for k in range(1, 3):
            d = 0.0
            rk = r - k
            pk = p - k
            if r >= k:
                a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                d = a[s2, 0] * ndu[rk, pk]
            j1 = 1 if rk >= -1 else -rk
            j2 = k - 1 if r - 1 <= pk else p - r
            for j in range(j1, j2 + 1):
                a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                d += a[s2, j] * ndu[rk + j, pk]
            if r <= pk:
                a[s2, k] = -a[s1, k - 1] / ndu[pk + 1, r]
                d += a[s2, k] * ndu[r, pk]
            ders[k, r] = d
            s1, s2 = s2, s1
    ders[1] *= p
    ders[2] *= p * (p - 1)
    return ders[0], ders[1], ders[2]


def periodic_interpolation_matrix(t_keys: np.ndarray, t_samples: np.ndarray) -> np.ndarray:
    """Weights (S, K) of the C2 periodic cubic spline through values at ``t_keys``.

    The spline has its breakpoints at the keys (the paper's code uses the key parameters as the
    knots of the interpolating periodic cubic B-spline, which spans the same space), so
    ``f(t_samples) = W @ f(t_keys)`` for any values at the keys, and ``W`` has a row of ones
    when ``t_samples`` hits a key.

    Parameters
    ----------
    t_keys : (K,) float
        Strictly increasing key parameters within one period, ``K >= 3``.
    t_samples : (S,) float
        Parameters to evaluate at (wrapped into the period).
    """
    tk = np.asarray(t_keys, dtype=np.float64)
    k = tk.size
    if k < 3 or not np.all(np.diff(tk) > 0.0) or tk[-1] - tk[0] >= 1.0:
        raise ValueError("key parameters must be >= 3, strictly increasing, within one period")
    h = np.diff(np.append(tk, tk[0] + 1.0))  # interval lengths, interval i = [t_i, t_{i+1})
    # Second derivatives M solve the cyclic tridiagonal system A M = B f.
    a = np.zeros((k, k))
    b = np.zeros((k, k))
    for i in range(k):
        hp, hn = h[i - 1], h[i]
        a[i, (i - 1) % k] += hp / 6.0
        a[i, i] += (hp + hn) / 3.0
        a[i, (i + 1) % k] += hn / 6.0
        b[i, (i + 1) % k] += 1.0 / hn
        b[i, i] -= 1.0 / hn + 1.0 / hp
        b[i, (i - 1) % k] += 1.0 / hp
    m_of_f = np.linalg.solve(a, b)  # (K, K): second derivatives as a linear map of the values
    ts = tk[0] + np.mod(np.asarray(t_samples, dtype=np.float64) - tk[0], 1.0)
    interval = np.clip(np.searchsorted(np.append(tk, tk[0] + 1.0), ts, side="right") - 1, 0, k - 1)
    w = np.zeros((ts.size, k))
    for n, (t, i) in enumerate(zip(ts, interval)):
        j = (i + 1) % k
        hi = h[i]
        s = (t - tk[i]) / hi
        # f(t) = (1-s) f_i + s f_j + hi^2/6 [((1-s)^3 - (1-s)) M_i + (s^3 - s) M_j]
        w[n, i] += 1.0 - s
        w[n, j] += s
        w[n] += hi * hi / 6.0 * (((1.0 - s) ** 3 - (1.0 - s)) * m_of_f[i] + (s**3 - s) * m_of_f[j])
    return w
