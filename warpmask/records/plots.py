"""PNG plots of a design (needs matplotlib: ``pip install "warpmask[plots]"``).

* ``terms.png``: the objective and its terms per optimisation step (each relative to step 0);
* ``trajectory.png``: the contact force sum F_j [N^2] and the contact area sum S_j [mm^2] of
  every profile along the trajectory, initial vs optimised (the paper's Fig. 8 d and f);
* ``pressure.png``: the contact pressure [MPa] on the contact surface, unrolled (trajectory
  parameter t across, profile parameter u from the connector up), initial vs optimised, on one
  colour scale;
* ``cushion.png``: front view (looking along -Z onto the face) of the cushion at equilibrium on
  the face, coloured by contact pressure, initial vs optimised, on one colour scale.

With several faces (multi-expression) the trajectory and pressure plots are written per face,
``trajectory_expression_k.png``, ``pressure_expression_k.png`` and ``cushion_expression_k.png``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from warpmask.io.export import atomic_write
from warpmask.records.frame import RecordError, colour_scale

try:
    import matplotlib

    matplotlib.use("Agg")  # files only: never open a window or need a display
    import matplotlib.pyplot as plt
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise RecordError(f'plots need matplotlib ({exc}); install it with `pip install "warpmask[plots]"`') from None

TERM_KEYS = ("E_leak", "E_comf", "E_regu")


def write_plots(result, out: Path) -> dict:
    """Write the design's plots into ``out``; returns {name: path}."""
    out = Path(out)
    files = {"plot_terms": save_figure(_terms_figure(result), out / "terms.png")}
    designs = len(result.initial.measures)
    for d in range(designs):
        suffix = "" if designs == 1 else f"_expression_{d}"
        files[f"plot_trajectory{suffix}"] = save_figure(_trajectory_figure(result, d), out / f"trajectory{suffix}.png")
        files[f"plot_pressure{suffix}"] = save_figure(_pressure_figure(result, d), out / f"pressure{suffix}.png")
        files[f"plot_cushion{suffix}"] = save_figure(_front_view_figure(result, d), out / f"cushion{suffix}.png")
    return files


def save_figure(fig, path: Path) -> str:
    """Write ``fig`` as a PNG at ``path`` (atomically) and close it; returns the path."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return str(path)


def _terms_figure(result):
    history = result.optimiser.history
    steps = [r.step for r in history]
    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    objective = np.array([r.objective for r in history])
    ax.plot(steps, objective / objective[0], "k-", lw=2, label="objective E")
    for key in TERM_KEYS:
        values = np.array(
            [np.nan if r.evaluation.terms[0].get(key) is None else r.evaluation.terms[0][key] for r in history],
            dtype=float,
        )
        if np.isfinite(values[0]) and values[0] != 0.0:
            ax.plot(steps, values / values[0], marker=".", label=key)
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("value / value at step 0")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title(f"{result.setup.scene.name}: objective terms ({result.optimiser.stop.value})", fontsize=10)
    return fig


def _trajectory_figure(result, d: int):
    before, after = result.initial.measures[d], result.final.measures[d]
    t = np.arange(before.force_sum.size)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True, layout="constrained")
    for ax, key, label in ((axes[0], "force_sum", "F_j [N^2]"), (axes[1], "area_sum", "S_j [mm^2]")):
        ax.plot(t, getattr(before, key), color="0.5", label="initial")
        ax.plot(t, getattr(after, key), color="C0", label="optimised")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend()
    axes[0].set_title("contact force and area of each profile along the trajectory", fontsize=10)
    axes[1].set_xlabel("profile j along the trajectory")
    return fig


def _pressure_figure(result, d: int):
    grid = result.setup.model.topology.surface_grid  # (n_t, n_u)
    maps = [result.initial.measures[d].pressure[grid].T, result.final.measures[d].pressure[grid].T]
    top = colour_scale(np.concatenate([m.ravel() for m in maps]))
    fig, axes = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True, layout="constrained")
    for ax, m, label in zip(axes, maps, ("initial", "optimised")):
        image = ax.imshow(m, origin="lower", aspect="auto", cmap="viridis", vmin=0.0, vmax=top, interpolation="nearest")
        ax.set_ylabel(f"{label}\nprofile node u")
    axes[1].set_xlabel("profile j along the trajectory")
    fig.colorbar(image, ax=axes, label="contact pressure [MPa]", extend="max")
    return fig


def _front_view_figure(result, d: int):
    """Front views of the initial and the optimised cushion at equilibrium (see :func:`comparison_figure`)."""
    panels = [
        (
            label,
            e.positions.numpy()[d],
            e.measures[d].pressure,
            f"E_leak {e.terms[d]['E_leak']:.4g}, E_comf {e.terms[d]['E_comf']:.3g} MPa^2",
        )
        for e, label in ((result.initial, "initial"), (result.final, "optimised"))
    ]
    return comparison_figure(result.setup.faces[d], result.setup.model.topology.contact_faces, panels)


def comparison_figure(face, tris: np.ndarray, panels: list):
    """Front views (looking along -Z) of cushions at equilibrium on one face, side by side on
    one pressure scale: the face's triangles shaded by their normal, each deformed contact
    surface (triangles ``tris``) over it coloured by the mean pressure of each triangle's nodes.
    ``panels``: (label, positions (N, 3) [mm], pressure (N,) [MPa], subtitle) per cushion."""
    from matplotlib.collections import PolyCollection

    top = colour_scale(np.concatenate([p for _, _, p, _ in panels]))
    cmap = plt.get_cmap("viridis")
    fv, ft = face.vertices, face.triangles
    fn = np.cross(fv[ft[:, 1]] - fv[ft[:, 0]], fv[ft[:, 2]] - fv[ft[:, 0]])
    shade = 0.35 + 0.6 * np.clip(fn[:, 2] / np.maximum(np.linalg.norm(fn, axis=1), 1e-30), 0.0, 1.0)
    face_rgba = np.column_stack([shade * 0.96, shade * 0.86, shade * 0.78, np.ones_like(shade)])
    face_order = np.argsort(fv[ft][:, :, 2].mean(axis=1))  # farthest from the viewer (smallest z) first
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 5), layout="constrained", squeeze=False)
    for ax, (label, x, pressure, subtitle) in zip(axes[0], panels):
        p = pressure[tris].mean(axis=1)
        rgba = cmap(np.clip(p / top, 0.0, 1.0))
        rgba[p <= 0.0] = (0.72, 0.76, 0.84, 1.0)
        ax.add_collection(
            PolyCollection(
                fv[ft][face_order][:, :, :2], facecolors=face_rgba[face_order], edgecolors="none", antialiased=False
            )
        )
        # The contact surface faces the skin: drawn over the face, nearest the skin last.
        order = np.argsort(-x[tris][:, :, 2].mean(axis=1))
        ax.add_collection(
            PolyCollection(x[tris][order][:, :, :2], facecolors=rgba[order], edgecolors="none", antialiased=False)
        )
        lo, hi = x.min(axis=0), x.max(axis=0)
        pad = 0.25 * (hi - lo).max()
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_title(f"{label}: {subtitle}", fontsize=9)
        ax.set_xlabel("x [mm]")
    axes[0][0].set_ylabel("y [mm]")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, top))
    fig.colorbar(sm, ax=axes[0].tolist(), label="contact pressure [MPa] (grey: no contact)", shrink=0.8, extend="max")
    return fig
