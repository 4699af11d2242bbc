"""fit.npz re-solved from the file alone, by an independent NumPy implementation of the energy it
documents (warpmask/commands/fit.py): its own textbook stiffness (tests/test_elastic.py), its own
tricubic Catmull-Rom interpolation of the stored contact grid, its own Newton iteration with a
dense solve.  Nothing of the library runs after the dump is written.

A wrong or missing term in the file (the grid, the weights of a tissue layer, the pressure load)
shows as a residual at the stored equilibrium and as a re-solve that lands elsewhere.
"""

import numpy as np
import pytest
from design_scenes import scene_file
from test_elastic import assemble_stiffness

from warpmask.cli import main


def _catmull_rom(t):
    """Weights (4,) of samples -1..2 at t in [0, 1) and their derivatives."""
    w = 0.5 * np.array([-(t**3) + 2 * t**2 - t, 3 * t**3 - 5 * t**2 + 2, -3 * t**3 + 4 * t**2 + t, t**3 - t**2])
    dw = 0.5 * np.array([-3 * t**2 + 4 * t - 1, 9 * t**2 - 10 * t, -9 * t**2 + 8 * t + 1, 3 * t**2 - 2 * t])
    return w, dw


def _phi(dump, x):
    """phi [mm] (N,) and its gradient (N, 3) at x (N, 3); +inf where a node feels no contact."""
    grid, origin, h = dump["contact_grid"], dump["contact_grid_origin"], float(dump["contact_grid_spacing"])
    phi, grad = np.full(len(x), np.inf), np.zeros((len(x), 3))
    for n, p in enumerate(x):
        g = (p - origin) / h
        i = np.floor(g).astype(int)
        if (i < 1).any() or (i > np.array(grid.shape) - 3).any():
            continue
        block = grid[i[0] - 1 : i[0] + 3, i[1] - 1 : i[1] + 3, i[2] - 1 : i[2] + 3]
        if (block >= float(dump["contact_rim_value"])).any():
            continue
        (wx, dx), (wy, dy), (wz, dz) = (_catmull_rom(f) for f in g - i)
        phi[n] = np.einsum("a,b,c,abc->", wx, wy, wz, block)
        grad[n] = [
            np.einsum("a,b,c,abc->", dx, wy, wz, block),
            np.einsum("a,b,c,abc->", wx, dy, wz, block),
            np.einsum("a,b,c,abc->", wx, wy, dz, block),
        ]
    return phi, grad / h


class FileEnergy:
    """E(x) = 1/2 u^T K u - load . u + sum_free w_i min(phi(x_i), 0)^2, u = x - X (the file's)."""

    def __init__(self, dump):
        assert str(dump["material_model"]) == "linear"
        self.dump = dump
        self.rest = dump["rest"]
        self.k = assemble_stiffness(self.rest, dump["tets"], float(dump["young"]), float(dump["poisson"]))
        self.free = np.flatnonzero(~dump["fixed"])
        self.dofs = (3 * self.free[:, None] + np.arange(3)).ravel()
        self.w = dump["contact_weights"]

    def parts(self, x):
        """Energy [N mm], gradient on the free dofs [N], Gauss-Newton Hessian there [N/mm], the
        contact force norm [N]."""
        u = (x - self.rest).ravel()
        phi, grad = _phi(self.dump, x)
        pen = np.where(np.isfinite(phi), np.minimum(phi, 0.0), 0.0)
        pen[self.dump["fixed"]] = 0.0
        contact = (2.0 * self.w * pen)[:, None] * grad  # dC/dx [N]
        g = self.k @ u - self.dump["load"].ravel() + contact.ravel()
        h = self.k.copy()
        for i in np.flatnonzero(pen < 0.0):
            h[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] += 2.0 * self.w[i] * np.outer(grad[i], grad[i])
        energy = 0.5 * u @ self.k @ u - self.dump["load"].ravel() @ u + np.sum(self.w * pen**2)
        return energy, g[self.dofs], h[np.ix_(self.dofs, self.dofs)], np.linalg.norm(contact[self.free])

    def relative_residual(self, x):
        _, g, _, contact = self.parts(x)
        return np.linalg.norm(g) / contact

    def newton(self, x, steps=40):
        """Gauss-Newton with backtracking on the energy from x (free nodes), to a relative residual of 1e-9."""
        x = x.copy()
        for _ in range(steps):
            energy, g, h, contact = self.parts(x)
            if np.linalg.norm(g) <= 1e-9 * contact:
                break
            p = np.linalg.solve(h, -g)
            for a in 0.5 ** np.arange(30):
                trial = x.copy()
                trial[self.free] += a * p.reshape(-1, 3)
                if self.parts(trial)[0] <= energy + 1e-4 * a * (g @ p):
                    break
            x = trial
        return x


@pytest.mark.parametrize(
    "tables",
    [
        {},
        {"tissue": {"thickness": 3.0}},  # per-node contact weights
        {"therapy": {"pressure": 12.0, "strap_force": 30.0}},  # the pressure load, a moved frame
    ],
    ids=["plain", "tissue", "therapy"],
)
def test_fit_npz_re_solves_from_the_file_alone(tmp_path, tables):
    out = tmp_path / "fit"
    assert main(["fit", str(scene_file(tmp_path, **tables)), "--out", str(out), "--dump", "--quiet"]) == 0
    dump = dict(np.load(out / "fit.npz"))
    energy = FileEnergy(dump)
    x = dump["deformed"]
    # The stored equilibrium balances the file's energy as the solver's tolerance says (1e-6).
    assert energy.relative_residual(x) < 2e-6
    assert (_phi(dump, x)[0][~dump["fixed"]] < 0.0).sum() > 5  # in contact
    if "therapy" in tables:
        assert np.abs(dump["load"]).max() > 0.0
    if "tissue" in tables:
        assert np.ptp(dump["contact_weights"][~dump["fixed"]]) > 0.0
    # From 0.05 mm off, the independent Newton comes back to the stored equilibrium.
    rng = np.random.default_rng(0)
    start = x.copy()
    start[energy.free] += rng.normal(scale=0.05, size=(energy.free.size, 3))
    again = energy.newton(start)
    assert energy.relative_residual(again) < 1e-7  # Gauss-Newton blocks: linear convergence at the end
    assert np.abs(again - x).max() < 1e-4
