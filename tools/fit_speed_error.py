"""Speed against error of the quasi-static fit, from the JSON files of ``tools/bench_fit.py``.

    python tools/bench.py speed-error --out docs/fit_speed_error.md [FILE.json ...]

Without files it reads ``docs/bench/fit_cpu.json`` and every other ``docs/bench/fit_*.json`` (not the L-BFGS
baseline's) (GPU files such as ``fit_h100.json``, written on the device); an absent CPU file is listed as such.
Produce a file with, e.g.::

    python tools/bench.py fit --device cpu --out docs/bench/fit_cpu.json

Writes ``--out`` (markdown): per file the device as the file records it, the reference and the
tolerance solve, and the fixed-iteration solve's error [mm] (max node distance to the file's own
converged reference) and relative residual against the iteration counts (Newton x PCG); then,
where several files bench the same scene, a comparison across devices.  With matplotlib (an
optional extra, not a dependency of warpmask) it also writes a PNG of error against time beside
the markdown; without it the markdown says the plot was skipped.  All outputs are written
atomically.  Nothing here is measured: every number comes from the input files.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tools.common import command_line, provenance, study_parser, write_text

DEFAULT_FILES = ("docs/bench/fit_cpu.json",)
MISMATCH_FACTOR = 10.0  # errors of the same (Newton, PCG) differing by more than this are flagged


def load(paths: list[str], defaults: bool) -> tuple[list[dict], list[str]]:
    found, missing = [], []
    names = list(paths)
    if defaults:
        names = list(DEFAULT_FILES) + sorted(
            str(p)
            for p in Path("docs/bench").glob("fit_*.json")
            if str(p) not in DEFAULT_FILES and not p.name.startswith("fit_baseline")
        )
    for name in names:
        p = Path(name)
        if not p.is_file():
            missing.append(name)
            continue
        try:
            data = json.loads(p.read_text())
            data["fixed_iterations"]  # noqa: B018 - must be a bench_fit file
        except (ValueError, KeyError) as exc:
            missing.append(f"{name} (not a bench_fit.py result: {type(exc).__name__}: {exc})")
            continue
        data["_file"] = name
        found.append(data)
    return found, missing


def _f(v, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def file_section(d: dict) -> list[str]:
    ref, tol = d.get("reference", {}), d.get("tolerance_solve", {})
    rows = d["fixed_iterations"]
    graph = any("graph_time_s" in r for r in rows)
    lines = [
        f"## `{d['_file']}`",
        "",
        f"- device (as recorded): **{d.get('device', 'not recorded')}**",
        f"- scene `{d.get('scene')}`: {d.get('tets')} tets, {d.get('nodes')} nodes; contact weight "
        f"{d.get('contact_weight_N_per_mm', 'not recorded in the file')} N/mm",
        f"- reference (error 0 by definition): {ref.get('status')}, relative residual "
        f"{_f(ref.get('relative_residual'), '.1e')}, "
        f"{ref.get('newton_iterations')} Newton / {ref.get('cg_iterations')} PCG, {_f(ref.get('time_s'), '.2f')} s, "
        f"max penetration {_f(ref.get('max_penetration_mm'), '.4f')} mm, energy {_f(ref.get('energy_Nmm'), '.6f')} N "
        "mm",
        "",
        "Tolerance solve (the library default, `mode = tolerance`):",
        "",
        "| status | rel. residual | Newton / PCG | time [s] | error [mm] | max pen. [mm] |",
        "|---|---:|---:|---:|---:|---:|",
        f"| {tol.get('status')} | {_f(tol.get('relative_residual'), '.2e')} | {tol.get('newton_iterations')} / "
        f"{tol.get('cg_iterations')} | "
        f"{_f(tol.get('time_s'), '.3f')} | {_f(tol.get('error_mm'), '.2e')} | "
        f"{_f(tol.get('max_penetration_mm'), '.4f')} |",
        "",
        "Fixed-iteration solve (`mode = fixed`, Newton x PCG iterations, on-device line search; PCG 0: each "
        "Newton step solved exactly by the band's factor):",
        "",
        "| Newton | PCG per Newton | PCG total | time [s] |"
        + (" CUDA graph [s] |" if graph else "")
        + " error [mm] | rel. residual |",
        "|---:|---:|---:|---:|" + ("---:|" if graph else "") + "---:|---:|",
    ]
    for r in rows:
        g = f" {_f(r.get('graph_time_s'), '.4f')} |" if graph else ""
        lines.append(
            f"| {r['newton']} | {r['cg']} | {r['newton'] * r['cg']} | {r['time_s']:.4f} |{g} {r['error_mm']:.2e} | "
            f"{r['relative_residual']:.2e} |"
        )
    newtons = sorted({r["newton"] for r in rows})
    cgs = sorted({r["cg"] for r in rows})
    by = {(r["newton"], r["cg"]): r for r in rows}
    lines += [
        "",
        "Error [mm] against the iteration counts (rows: Newton iterations, columns: PCG iterations per Newton step):",
        "",
    ]
    lines += ["| Newton \\ PCG | " + " | ".join(str(c) for c in cgs) + " |", "|---:|" + "---:|" * len(cgs)]
    for n in newtons:
        lines.append(
            f"| {n} | " + " | ".join(_f(by[(n, c)]["error_mm"] if (n, c) in by else None, ".2e") for c in cgs) + " |"
        )
    tol_err = tol.get("error_mm")
    for c in cgs:
        series = [by[(n, c)] for n in newtons if (n, c) in by]
        if len(series) >= 2 and tol_err is not None:
            a, b = series[-2], series[-1]
            if b["error_mm"] > 10.0 * tol_err and b["error_mm"] >= 0.5 * a["error_mm"]:
                lines += [
                    "",
                    f"**Stall:** with {c} PCG iterations per Newton step the error no longer falls: "
                    f"{a['error_mm']:.2e} mm after {a['newton']} Newton steps, {b['error_mm']:.2e} mm after "
                    f"{b['newton']} "
                    f"(the tolerance solve reaches {tol_err:.1e} mm).",
                ]
    reach = [r for r in rows if tol_err is not None and r["error_mm"] <= tol_err]
    if reach:
        best = min(reach, key=lambda r: r["time_s"])
        lines += [
            "",
            f"The cheapest fixed solve at least as accurate as the tolerance solve: {best['newton']} x {best['cg']} "
            f"({best['time_s']:.3f} s, error {best['error_mm']:.1e} mm) against {tol['time_s']:.3f} s.",
        ]
    else:
        lines += ["", "No fixed-iteration setting of this file is as accurate as the tolerance solve."]
    lines.append("")
    return lines


def compare(files: list[dict]) -> list[str]:
    lines = []
    by_scene: dict[str, list[dict]] = {}
    for d in files:
        by_scene.setdefault(d.get("scene"), []).append(d)
    for scene, group in by_scene.items():
        if len(group) < 2:
            continue
        lines += [f"## Across devices: scene `{scene}`", ""]
        lines += [
            "| file | device | tets | w_c [N/mm] | reference energy [N mm] | reference max pen. [mm] | tolerance solve "
            "[s] | tolerance error [mm] |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for d in group:
            ref, tol = d.get("reference", {}), d.get("tolerance_solve", {})
            w = d.get("contact_weight_N_per_mm")
            lines.append(
                f"| `{d['_file']}` | {d.get('device')} | {d.get('tets')} | "
                f"{'not recorded' if w is None else format(w, 'g')} | "
                f"{_f(ref.get('energy_Nmm'), '.8f')} | {_f(ref.get('max_penetration_mm'), '.6f')} | "
                f"{_f(tol.get('time_s'), '.3f')} | {_f(tol.get('error_mm'), '.1e')} |"
            )
        keys = sorted(set.intersection(*[{(r["newton"], r["cg"]) for r in d["fixed_iterations"]} for d in group]))
        if keys:
            lines += [
                "",
                "Fixed-iteration solve, same (Newton, PCG) on each device: error [mm] / relative residual / time [s] "
                "(kernel by kernel; after it, replayed as a CUDA graph where the file has it)",
                "",
            ]
            lines += [
                "| Newton x PCG | " + " | ".join(f"`{Path(d['_file']).name}`" for d in group) + " |",
                "|---|" + "---:|" * len(group),
            ]
            flagged = []
            for k in keys:
                cells, errs = [], []
                for d in group:
                    r = next(r for r in d["fixed_iterations"] if (r["newton"], r["cg"]) == k)
                    graph = f", graph {r['graph_time_s']:.3f}" if "graph_time_s" in r else ""
                    cells.append(f"{r['error_mm']:.2e} / {r['relative_residual']:.1e} / {r['time_s']:.3f}{graph}")
                    errs.append(max(r["error_mm"], 1e-300))
                if max(errs) / min(errs) > MISMATCH_FACTOR:
                    flagged.append(f"{k[0]} x {k[1]}")
                lines.append(f"| {k[0]} x {k[1]} | " + " | ".join(cells) + " |")
            lines.append("")
            e_ref = [d.get("reference", {}).get("energy_Nmm") for d in group]
            same_problem = all(e is not None for e in e_ref) and (max(e_ref) - min(e_ref)) <= 1e-6 * abs(max(e_ref))
            if flagged:
                lines.append(
                    f"**Mismatch:** the fixed-iteration errors differ by more than {MISMATCH_FACTOR:g}x between the "
                    "files at "
                    f"{', '.join(flagged)}"
                    + (
                        ", although their references agree (same energy to 1e-6 relative), so the devices solved the "
                        "same problem. "
                        "The fixed-iteration path is meant to be the same arithmetic on every device; either the files "
                        "were written "
                        "by different versions of the solver or the fixed-iteration solve behaves differently on one "
                        "device."
                        if same_problem
                        else "; their references differ too (a different energy: another contact weight or solver "
                        "version), so the files do not bench the same problem: rerun `tools/bench_fit.py` for the "
                        "older file at the current defaults."
                    )
                )
                lines.append("")
    return lines


def plot(files: list[dict], png: Path) -> str:
    """Error against time (log-log) for every file; returns a line for the markdown."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return (
            "matplotlib is not installed (it is optional, not a warpmask dependency): no plot was written; "
            "`pip install matplotlib` and rerun for one."
        )
    from warpmask.io.export import atomic_write

    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, d in enumerate(files):
        c = colors[i % len(colors)]
        w = d.get("contact_weight_N_per_mm")
        label = f"{d.get('device')} ({Path(d['_file']).name}, w_c {'?' if w is None else format(w, 'g')})"
        rows = d["fixed_iterations"]
        for cg, marker in zip(sorted({r["cg"] for r in rows}), "osd^v<>"):
            pts = sorted((r for r in rows if r["cg"] == cg), key=lambda r: r["newton"])
            err = [max(r["error_mm"], 1e-12) for r in pts]
            solve = f"{cg} PCG/Newton" if cg else "exact band steps"
            ax.plot([r["time_s"] for r in pts], err, marker=marker, color=c, label=f"{label}: fixed, {solve}")
            if all("graph_time_s" in r for r in pts):
                ax.plot(
                    [r["graph_time_s"] for r in pts],
                    err,
                    marker=marker,
                    color=c,
                    linestyle=":",
                    label=f"{label}: fixed, {solve}, CUDA graph",
                )
            for r in pts:
                ax.annotate(
                    str(r["newton"]),
                    (r["time_s"], max(r["error_mm"], 1e-12)),
                    textcoords="offset points",
                    xytext=(3, 3),
                    fontsize=7,
                    color=c,
                )
        tol = d.get("tolerance_solve", {})
        if tol.get("time_s") and tol.get("error_mm") is not None:
            ax.plot(
                [tol["time_s"]],
                [max(tol["error_mm"], 1e-12)],
                marker="*",
                markersize=14,
                color=c,
                linestyle="none",
                label=f"{label}: tolerance solve",
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("solve time [s] (median)")
    ax.set_ylabel("max node error vs converged reference [mm]")
    ax.set_title("Quasi-static fit: error against time (labels: Newton iterations)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    atomic_write(png, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)
    return (
        f"![error against time]({png.name})\n\n"
        f"Plot: `{png}` (error against solve time, log-log; written with matplotlib, optional)."
    )


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument(
        "files",
        nargs="*",
        help="bench_fit.py JSON files (default: docs/bench/fit_cpu.json, fit_h100.json, other fit_*.json)",
    )
    parser.add_argument("--out", default="docs/fit_speed_error.md")
    parser.add_argument("--png", default=None, help="plot file (default: the markdown's stem + .png)")
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)
    files, missing = load(args.files, defaults=not args.files)
    out = Path(args.out)
    png = Path(args.png) if args.png else out.with_suffix(".png")
    lines = [
        "# Quasi-static fit: speed against error",
        "",
        "Generated by `tools/fit_speed_error.py` from the JSON files of `tools/bench_fit.py` (do not edit by hand); "
        "every number is read from those files.",
        "",
        f"- command: `{command_line()}`",
        f"- code: {provenance()} (of this checkout when the summary was written; each input below names the code it "
        "was measured with)",
        "- error: max node distance [mm] of the solve's equilibrium to a tightly converged reference "
        "(relative residual 1e-10) computed on the same device; times are wall-clock medians; "
        "relative residual = ||f_free|| / ||f_contact||.",
        "- inputs: "
        + (
            ", ".join(
                f"`{d['_file']}` ({d.get('device')}; {d.get('header', {}).get('provenance', 'code not recorded')})"
                for d in files
            )
            or "none"
        ),
    ]
    for m in missing:
        lines.append(f"- not present: `{m}`")
    lines.append("")
    for d in files:
        lines += file_section(d)
    lines += compare(files)
    if files and not args.no_plot:
        lines += ["## Plot", "", plot(files, png), ""]
    write_text(out, "\n".join(lines))
    if not args.files:
        section = [
            "## The fit: speed against error (`tools/bench_fit.py`, `tools/fit_speed_error.py`)",
            "",
            "The default scene's fit, every device's tolerance solve and fixed-iteration solves against a converged "
            "reference; the",
            "per-device tables: `docs/fit_speed_error.md`.",
            "",
            *compare(files),
            f"![error against solve time]({png.name})" if files and not args.no_plot else "",
        ]
        write_text(Path("docs/bench/section_fit.md"), "\n".join(section) + "\n")
    print(f"wrote {out}" + ("" if args.no_plot or not files else f" (plot: {png} if matplotlib is available)"))
    return 0 if files else 1


if __name__ == "__main__":
    sys.exit(main())
