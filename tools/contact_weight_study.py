"""Penalty contact weight w_c: penetration against cost, and what it does to the fit's measures.

    WARPMASK_DATA=/path/to/data python tools/bench.py contact-weight --out docs/contact_weight.md

For each scene (default: the shipped ``default`` scene and ``ict_mean_full_face``, the ICT mean
neutral face with the full-face template and detected landmarks) and each w_c (default 10, 30,
100, 300, 1000, 3000 N/mm) the fit is solved in tolerance mode from the rest state, in two passes:

1. **library defaults**: only ``contact_weight`` changed (the Newton cap is the library's
   ``SolverSettings.newton_iterations``);
2. **raised Newton cap** (``--newton-cap``, default 200; 0 skips the pass): only the weights whose
   first solve stopped at the default cap, not converged, are solved again, for the cost of
   reaching the tolerance with a stiff penalty.

Recorded: status, max penetration [mm], solve time (median of ``--repeat`` solves, without the
distance grid's set-up) [s], Newton / PCG iterations, relative residual, E_leak, E_comf, total
force [N], max pressure [MPa].

The measures' bias from the penalty is judged against their limit w_c -> infinity, estimated by
Richardson extrapolation from the two largest converged weights, assuming M(w) = M_inf + c / w
(the penetration, and with it the bias, falls like 1 / w; the reading checks that exponent).
The recommended w_c is the smallest (best conditioned, cheapest) one that, on every scene,
converges, keeps the deepest penetration at or below ``--penetration-tol`` mm and keeps E_leak,
E_comf and the total force within ``--measure-tol`` (relative) of the extrapolated limit; it is
given for each pass.

Writes the markdown ``--out`` and a JSON beside it (same stem), atomically.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from tools.common import load_average, run_header, study_parser, write_json, write_text

MEASURES = ("E_leak", "E_comf", "total_force_N")
OK = "converged"


def solve_row(setup, scene, w: float, overrides: dict, repeat: int) -> dict:
    import warp as wp

    from warpmask.commands.fit import fit, solver_settings
    from warpmask.sim.solver import SolverQuasiStatic

    row = {"contact_weight": w}
    try:
        settings = solver_settings(scene.solver, contact_weight=w, **overrides)
        row["newton_cap"] = settings.newton_iterations
        t0 = time.perf_counter()
        result = fit(setup, settings)
        row["fit_time_s"] = time.perf_counter() - t0
        times = [result.report.time_s]
        solver = SolverQuasiStatic(setup.model, settings)
        for _ in range(repeat - 1):
            wp.synchronize()
            t0 = time.perf_counter()
            solver.solve(setup.model.state())
            wp.synchronize()
            times.append(time.perf_counter() - t0)
        solve, meas = result.report.to_mapping(0), result.measures.to_mapping()
        row.update(
            status=solve["status"],
            max_penetration_mm=solve["max_penetration_mm"],
            solve_time_s=float(np.median(times)),
            solve_times_s=times,
            newton_iterations=solve["newton_iterations"],
            pcg_iterations=solve["cg_iterations"],
            relative_residual=solve["relative_residual"],
            contact_force_norm_N=solve["contact_force_norm_N"],
            energy_Nmm=solve["energy_Nmm"],
            E_leak=meas["E_leak"],
            E_comf=meas["E_comf"],
            total_force_N=meas["total_force_N"],
            max_pressure_MPa=meas["max_pressure_MPa"],
            V_contact=meas["V_contact"],
        )
    except Exception as exc:
        row.update(status="error", error=f"{type(exc).__name__}: {exc}")
    return row


def study_scene(name: str, weights: list[float], passes: list[dict], device: str, repeat: int) -> dict:
    from warpmask.commands.placement import setup_scene
    from warpmask.io.scene import load_scene

    entry = {"scene": name, "passes": {}}
    try:
        scene = load_scene(name)
        setup = setup_scene(scene, device=device)
    except Exception as exc:
        entry["error"] = f"{type(exc).__name__}: {exc}"
        return entry
    entry.update(
        face=setup.face.name,
        cushion=setup.design.name,
        tets=int(setup.model.tet_count),
        nodes=int(setup.model.node_count),
    )
    first = None
    for p in passes:
        rows = entry["passes"].setdefault(p["name"], [])
        for w in weights:
            before = None if first is None else next((r for r in first if r["contact_weight"] == w), None)
            if before is not None and before.get("status") in (OK, "no-contact", "error"):
                # Only a solve stopped short by the Newton cap is worth repeating with a higher cap.
                rows.append({**before, "from_pass": passes[0]["name"]})
                continue
            row = solve_row(setup, scene, w, p["overrides"], repeat)
            rows.append(row)
            print(
                json.dumps(
                    {"scene": name, "pass": p["name"], **{k: v for k, v in row.items() if k != "solve_times_s"}}
                ),
                flush=True,
            )
        first = rows if first is None else first
    return entry


def _k(w: float) -> str:
    """The JSON key of a weight (10 and 10.0 alike)."""
    return f"{float(w):g}"


def _converged(rows):
    return [r for r in rows if r.get("status") == OK]


def extrapolate(rows: list[dict]) -> dict | None:
    """M_inf from the two largest converged weights, M(w) = M_inf + c / w."""
    conv = sorted(_converged(rows), key=lambda r: r["contact_weight"])
    if len(conv) < 2:
        return None
    a, b = conv[-2], conv[-1]
    w1, w2 = a["contact_weight"], b["contact_weight"]
    out = {"from_weights": [w1, w2]}
    for m in MEASURES:
        if a.get(m) is None or b.get(m) is None:
            out[m] = None
        else:
            out[m] = (w2 * b[m] - w1 * a[m]) / (w2 - w1)
    return out


def analyse(doc: dict, default_w: float, pen_tol: float, measure_tol: float) -> dict:
    names = [p["name"] for p in doc["passes"]]
    ref_pass = names[-1]  # the most converged pass gives the limit
    out = {
        "rule": {"penetration_tol_mm": pen_tol, "measure_tol": measure_tol},
        "default_weight": default_w,
        "reference_pass": ref_pass,
        "scenes": {},
        "passes": {},
    }
    for e in doc["scenes"]:
        if "error" in e:
            continue
        info = {"limit": extrapolate(e["passes"].get(ref_pass, [])) or extrapolate(e["passes"].get(names[0], []))}
        for pname, rows in e["passes"].items():
            good = [r for r in rows if r.get("status") not in (None, "error") and r["max_penetration_mm"] > 0]
            pi = {}
            if len(good) >= 2:
                w = np.log([r["contact_weight"] for r in good])
                pi["penetration_exponent"] = float(np.polyfit(w, np.log([r["max_penetration_mm"] for r in good]), 1)[0])
            lim = info["limit"]
            dev = {}
            for r in rows:
                if r.get("status") in (None, "error") or lim is None:
                    continue
                dev[_k(r["contact_weight"])] = {
                    m: (None if r.get(m) is None or not lim.get(m) else float(abs(r[m] - lim[m]) / abs(lim[m])))
                    for m in MEASURES
                }
            pi["deviation_from_limit"] = dev
            base = next((r for r in rows if r["contact_weight"] == default_w and r.get("status") != "error"), None)
            if base is not None:
                pi["time_ratio_to_default"] = {
                    _k(r["contact_weight"]): r["solve_time_s"] / base["solve_time_s"]
                    for r in rows
                    if r.get("status") != "error"
                }
            info[pname] = pi
        out["scenes"][e["scene"]] = info
    for pname in names:
        weights = sorted({r["contact_weight"] for e in doc["scenes"] for r in e.get("passes", {}).get(pname, [])})
        verdict = {}
        for w in weights:
            why = []
            for e in doc["scenes"]:
                if "error" in e:
                    why.append(f"{e['scene']}: set-up failed")
                    continue
                r = next((r for r in e["passes"].get(pname, []) if r["contact_weight"] == w), None)
                if r is None or r.get("status") != OK:
                    why.append(f"{e['scene']}: {'missing' if r is None else r.get('status')}")
                    continue
                if r["max_penetration_mm"] > pen_tol:
                    why.append(f"{e['scene']}: penetration {r['max_penetration_mm']:.3f} mm")
                d = out["scenes"][e["scene"]].get(pname, {}).get("deviation_from_limit", {}).get(_k(w))
                if d is None:
                    why.append(f"{e['scene']}: no limit to compare with")
                else:
                    bad = [f"{m} {100 * v:.1f} %" for m, v in d.items() if v is None or v > measure_tol]
                    if bad:
                        why.append(f"{e['scene']}: " + ", ".join(bad))
            verdict[_k(w)] = why
        passing = [w for w in weights if not verdict[_k(w)]]
        out["passes"][pname] = {
            "failures": verdict,
            "passing_weights": passing,
            "recommended_weight": passing[0] if passing else None,
        }
    return out


def _f(v, fmt):
    return "—" if v is None else format(v, fmt)


def to_markdown(doc: dict) -> str:
    m, a = doc["machine"], doc["analysis"]
    lines = [
        "# Contact penalty weight w_c: penetration against cost",
        "",
        "Generated by `tools/contact_weight_study.py`; every number below was measured by that run (do not edit by "
        "hand).",
        "",
        f"- command: `{doc['command']}`",
        f"- date: {doc['date']} (run took {doc['wall_time_s']:.0f} s); code: {doc['provenance']}",
        f"- machine: {m['cpu_model']}, {m['logical_cpus']} logical CPUs ({m['usable_cpus']} usable); Python "
        f"{m['python']}, Warp {m['warp']}, device `{doc['device']}`",
        f"- load average (1, 5, 15 min) at start / end: {doc['load_start']} / {doc['load_end']} (a shared machine: "
        "times are indicative to ~10 %)",
        f"- solve: tolerance mode (relative residual <= {doc['tolerance']:g}), from the rest state; solve time = "
        "median of "
        f"{doc['repeat']} solve(s), without the distance grid's set-up",
        "",
        "The energy is 1/2 (x - X)^T K (x - X) + w_c sum min(phi, 0)^2, so a node pressed with force f sinks "
        "about f / (2 w_c) into the skin: the penetration should fall like 1 / w_c, while the contact blocks of K + C "
        "stiffen and the Newton iteration has a sharper kink to resolve.",
        "",
        "Δ columns: |M(w_c) - M_inf| / |M_inf| for E_leak / E_comf / total force, with M_inf the w_c -> infinity limit "
        "extrapolated from the two largest converged weights of the last pass (M = M_inf + c / w_c).",
        "",
    ]
    for e in doc["scenes"]:
        lines += [
            f"## `{e['scene']}`" + (f": {e['face']}, {e['cushion']} cushion, {e['tets']} tets" if "face" in e else ""),
            "",
        ]
        if "error" in e:
            lines += [f"Set-up failed: {e['error']}", ""]
            continue
        info = a["scenes"][e["scene"]]
        lim = info.get("limit")
        if lim:
            lines += [
                f"Extrapolated limit (from w_c = {lim['from_weights'][0]:g}, {lim['from_weights'][1]:g}): "
                f"E_leak {_f(lim['E_leak'], '.5g')}, E_comf {_f(lim['E_comf'], '.4e')}, total force "
                f"{_f(lim['total_force_N'], '.3f')} N.",
                "",
            ]
        for k, (pname, rows) in enumerate(e["passes"].items()):
            pi = info.get(pname, {})
            caps = sorted({r["newton_cap"] for r in rows if "from_pass" not in r and r.get("newton_cap")})
            cap = ", ".join(map(str, caps)) or doc["passes"][k]["overrides"].get(
                "newton_iterations", doc["default_newton_cap"]
            )
            lines += [f"### {pname} (Newton cap {cap})", ""]
            if rows and all("from_pass" in r for r in rows):
                lines += [
                    "Every solve of the first pass ended converged (or failed outright) within its Newton cap: "
                    f"nothing to rerun with cap {cap}.",
                    "",
                ]
                continue
            head = [
                "w_c [N/mm]",
                "status",
                "max pen. [mm]",
                "solve [s]",
                "Newton / PCG",
                "rel. residual",
                "E_leak",
                "E_comf [MPa²]",
                "total force [N]",
                "max pressure [MPa]",
                "Δ E_leak / E_comf / force",
            ]
            lines += ["| " + " | ".join(head) + " |", "|---:|---|" + "---:|" * (len(head) - 2)]
            devs = pi.get("deviation_from_limit", {})
            for r in rows:
                if r.get("status") == "error":
                    lines.append(f"| {r['contact_weight']:g} | error: {r['error']} |" + " — |" * (len(head) - 2))
                    continue
                d = devs.get(_k(r["contact_weight"]), {})
                dtxt = " / ".join("—" if d.get(k) is None else f"{100 * d[k]:.1f} %" for k in MEASURES)
                lines.append(
                    f"| {r['contact_weight']:g} | {r['status']}{' (first pass)' if 'from_pass' in r else ''} | "
                    f"{r['max_penetration_mm']:.4f} | {r['solve_time_s']:.2f} | "
                    f"{r['newton_iterations']} / {r['pcg_iterations']} | {r['relative_residual']:.2e} | "
                    f"{r['E_leak']:.5g} | "
                    f"{_f(r['E_comf'], '.4e')} | {r['total_force_N']:.3f} | {r['max_pressure_MPa']:.4f} | {dtxt} |"
                )
            lines.append("")
            notes = []
            if "penetration_exponent" in pi:
                notes.append(f"penetration ~ w_c^{pi['penetration_exponent']:.2f} (least squares, log-log)")
            if "time_ratio_to_default" in pi:
                notes.append(
                    "solve time relative to w_c = "
                    + f"{a['default_weight']:g}: "
                    + ", ".join(f"{float(k):g}: {v:.2f}x" for k, v in pi["time_ratio_to_default"].items())
                )
            if notes:
                lines += ["; ".join(notes) + ".", ""]
    lines += ["## Reading", ""] + reading(doc) + ["", f"JSON with every field: `{doc['json']}`.", ""]
    return "\n".join(lines)


def reading(doc: dict) -> list[str]:
    """The conclusions, computed from the data (the rule is in the module docstring)."""
    a = doc["analysis"]
    rule, dw = a["rule"], a["default_weight"]
    names = [p["name"] for p in doc["passes"]]
    out = []
    exps = [
        (s, i[names[-1]]["penetration_exponent"])
        for s, i in a["scenes"].items()
        if "penetration_exponent" in i.get(names[-1], {})
    ]
    at_default = [
        f"{r['max_penetration_mm']:.3f} mm on `{e['scene']}`"
        for e in doc["scenes"]
        if "error" not in e
        for r in e["passes"][names[0]]
        if r["contact_weight"] == dw and r.get("status") != "error"
    ]
    if exps:
        out.append(
            "- **Penetration** falls as "
            + ", ".join(f"w_c^{x:.2f} on `{s}`" for s, x in exps)
            + " (the penalty law predicts w_c^-1): ten times the weight gives a tenth of the penetration."
            + (
                f" At the library default w_c = {dw:g} N/mm: " + ", ".join(at_default) + "."
                if at_default
                else f" The library default w_c = {dw:g} N/mm is not in this sweep."
            )
        )
    for e in doc["scenes"]:
        if "error" in e:
            continue
        for pname in names:
            rows = [r for r in e["passes"][pname] if r.get("status") != "error"]
            if len(rows) < 2 or all("from_pass" in r for r in rows):
                continue
            bad = [r for r in rows if r["status"] != OK]
            txt = "; ".join(
                f"{r['contact_weight']:g}: {r['solve_time_s']:.2f} s, {r['newton_iterations']} Newton / "
                f"{r['pcg_iterations']} PCG"
                for r in rows
            )
            tail = (
                "every solve converged"
                if not bad
                else "not converged at "
                + ", ".join(
                    f"w_c = {r['contact_weight']:g} (residual {r['relative_residual']:.1e} after "
                    f"{r['newton_iterations']} Newton)"
                    for r in bad
                )
            )
            out.append(f"- **Cost** on `{e['scene']}`, {pname}: {txt}. {tail[0].upper() + tail[1:]}.")
    for s, info in a["scenes"].items():
        d = info.get(names[-1], {}).get("deviation_from_limit", {}).get(_k(dw))
        if d:
            out.append(
                f"- **Measures** on `{s}` at the default w_c = {dw:g} differ from their w_c -> infinity limit by "
                + ", ".join(f"{k} {100 * v:.1f} %" for k, v in d.items() if v is not None)
                + " (E_leak counts profiles whose contact force is small, tanh(k |F|²), so it is the measure most "
                "sensitive to how soft the contact is)."
            )
    rule_txt = (
        f"converges on every scene, keeps the penetration <= {rule['penetration_tol_mm']:g} mm and keeps E_leak, "
        "E_comf and the "
        f"total force within {100 * rule['measure_tol']:g} % of their extrapolated limit"
    )
    out.append(f"- **Rule**: the smallest w_c that {rule_txt}.")
    for pname in names:
        if pname != names[0] and all(
            "from_pass" in r for e in doc["scenes"] for r in e.get("passes", {}).get(pname, [])
        ):
            continue  # identical to the first pass
        v = a["passes"][pname]
        rec = v["recommended_weight"]
        fails = v["failures"].get(_k(dw))
        if rec is None:
            head = "no w_c of the sweep meets the rule"
        elif rec == dw:
            head = f"the default w_c = {dw:g} N/mm is the one the rule picks"
        else:
            head = f"the rule picks w_c = {rec:g} N/mm"
        dtxt = (
            ""
            if fails is None
            else (f"; the default {dw:g} passes" if not fails else f"; the default {dw:g} fails: " + "; ".join(fails))
        )
        out.append(
            f"- **Choice, {pname}**: {head}{dtxt}. Weights that pass: "
            f"{', '.join(f'{w:g}' for w in v['passing_weights']) or 'none'}."
        )
        below = [
            (w, why) for w, why in v["failures"].items() if why and (rec is None or float(w) < rec) and float(w) != dw
        ]
        if below:
            out.append(
                "  Failing "
                + ("" if rec is None else "below it ")
                + "("
                + pname
                + "): "
                + "; ".join(f"w_c = {w}: " + "; ".join(why) for w, why in below)
                + "."
            )
    return out


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", default="docs/contact_weight.md")
    parser.add_argument("--scenes", nargs="+", default=["default", "ict_mean_full_face"])
    parser.add_argument("--weights", type=float, nargs="+", default=[10, 30, 100, 300, 1000, 3000])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeat", type=int, default=3, help="solves per weight (time = median)")
    parser.add_argument("--newton-cap", type=int, default=200, help="Newton cap of the second pass (0: skip it)")
    parser.add_argument("--penetration-tol", type=float, default=0.1, help="[mm] for the recommendation rule")
    parser.add_argument("--measure-tol", type=float, default=0.05, help="relative, for the recommendation rule")
    args = parser.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    from warpmask.sim.solver import DEFAULT_CONTACT_WEIGHT, SolverSettings

    weights = sorted(float(w) for w in args.weights)
    md_path = Path(args.out)
    json_path = md_path.with_suffix(".json")
    passes = [{"name": "library defaults", "overrides": {}}]
    if args.newton_cap > 0:
        passes.append({"name": "raised Newton cap", "overrides": {"newton_iterations": args.newton_cap}})
    doc = {
        **run_header(args.device),
        "repeat": args.repeat,
        "tolerance": SolverSettings().tolerance,
        "default_newton_cap": SolverSettings().newton_iterations,
        "passes": passes,
        "units": {"length": "mm", "force": "N", "pressure": "MPa", "weight": "N/mm", "time": "s"},
        "load_start": load_average(),
        "json": str(json_path),
    }
    start = time.perf_counter()
    doc["scenes"] = [study_scene(s, weights, passes, args.device, args.repeat) for s in args.scenes]
    doc["wall_time_s"] = time.perf_counter() - start
    doc["load_end"] = load_average()
    doc["analysis"] = analyse(doc, DEFAULT_CONTACT_WEIGHT, args.penetration_tol, args.measure_tol)
    write_json(json_path, doc)
    write_text(md_path, to_markdown(doc))
    print(f"wrote {md_path} and {json_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
