"""Write a mould (``warpmask mould DESIGN_DIR --out DIR``): STL pieces, ``mould.json``, ``mould.md``.

Files, every one written atomically, coordinates in mm in the design's head frame:

* ``mould_<piece>.stl`` (core, plug, key_1..4, corner_1..4, left, right): the pieces, watertight;
* ``cast_cushion.stl``: the cushion as the mould casts it (the shell at the mould's sampling);
* ``mould.json``: units, settings, the block (origin, axes, size), per piece its release
  direction, volume [mm^3], watertight flag, genus, components and release check
  (:class:`warpmask.mould.checks.ReleaseCheck`, past the pieces still in place), the channels,
  the registration, the volume balance and ``valid`` (every piece watertight, balanced, disjoint,
  every release clean);
* ``mould.md``: the same as tables, with how to print and cast;
* with ``picture``: a PNG of the pieces drawn apart around the cushion (needs matplotlib).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from warpmask.io.design_file import load_design_dir
from warpmask.io.export import atomic_write, write_mesh
from warpmask.mould.build import build_mould
from warpmask.mould.checks import Release, release_check, solid_report, volume_balance
from warpmask.mould.model import Mould, MouldSettings, Piece
from warpmask.mould.solids import MouldError, mesh_of


def _silent(stage: str) -> None:
    """No progress report."""


def mould_summary(mould: Mould, *, on_stage=_silent) -> dict:
    """The ``mould.json`` mapping of a built mould (runs every check; ``on_stage(text)`` before each)."""
    pieces = []
    for order, p in enumerate(mould.pieces, start=1):
        on_stage(f"checking piece {order} of {len(mould.pieces)} ({p.name}): watertight, release")
        entry = {"name": p.name, "kind": p.piece.value, "order": order, "release_direction": p.direction.tolist()}
        entry.update(solid_report(p))
        entry["release"] = release_check(mould, p).to_mapping()
        pieces.append(entry)
    on_stage("checking the volume balance and overlaps")
    balance = volume_balance(mould)
    lo, hi = np.array(mould.block.bounding_box()[:3]), np.array(mould.block.bounding_box()[3:])
    valid = all(e["watertight"] and e["volume_mm3"] > 0 for e in pieces) and balance["balanced"] and balance["disjoint"]
    valid = valid and all(e["release"]["status"] == Release.CLEAN.value for e in pieces)
    return {
        "design": mould.design.name,
        "units": {"length": "mm", "area": "mm^2", "volume": "mm^3"},
        "settings": mould.settings.to_mapping(),
        "demoulding_normal": mould.rotation[2].tolist(),
        "block": {"axes": mould.rotation.tolist(), "min_local_mm": lo.tolist(), "size_mm": (hi - lo).tolist()},
        "cushion_volume_mm3": float(mould.cushion.volume()),
        "pieces": pieces,
        "channels": [c.to_mapping() for c in mould.channels],
        "registration": {
            "ribs": "two half-round ribs along n on the left half's parting face (front and back of the block) in "
            "grooves of the right half",
            "core": "the core sits in a groove of the other pieces (its walls are the cushion's silhouettes along n)",
            "insert": "the ring's keys and corners hang on the halves by a lip in the top lip_mm of the block, the "
            "plug on the ring; the halves hold the ring from outside, the plug from inside",
            "rib_radius_mm": mould.settings.key_radius,
            "lip_mm": mould.settings.lip,
            "clearance_mm": mould.settings.clearance,
        },
        "balance": balance,
        "valid": bool(valid),
        "build_time_s": mould.seconds,
    }


def write_mould(mould: Mould, out: Path, *, picture: bool = False, on_stage=_silent) -> dict:
    """Write the pieces, ``cast_cushion.stl``, ``mould.json`` and ``mould.md`` into ``out``
    (``on_stage(text)`` says what comes next)."""
    out = Path(out)
    summary = mould_summary(mould, on_stage=on_stage)
    on_stage("writing the pieces")
    files = {}
    for p in mould.pieces:
        vertices, triangles = p.mesh
        files[p.name] = str(
            write_mesh(out / f"mould_{p.name}.stl", mould.to_head(vertices), triangles, watertight=True)
        )
    vertices, triangles = mould.cushion_mesh
    files["cast_cushion"] = str(
        write_mesh(out / "cast_cushion.stl", mould.to_head(vertices), triangles, watertight=True)
    )
    if picture:
        files["picture"] = str(write_picture(mould, out / "mould.png"))
    summary["files"] = files
    atomic_write(out / "mould.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))
    atomic_write(out / "mould.md", lambda tmp: tmp.write_text(markdown(summary)))
    return summary


def mould_design_dir(
    design_dir: Path,
    out: Path,
    settings: MouldSettings = MouldSettings(),
    *,
    picture: bool = False,
    device=None,
    on_stage=_silent,
) -> dict:
    """Build and write the mould of the design in ``design_dir``; errors name the folder;
    ``on_stage(text)`` says what comes next."""
    design = load_design_dir(design_dir)
    on_stage(f"building the {len(Piece)} kinds of piece with manifold3d booleans")
    try:
        mould = build_mould(design, settings, device=device)
    except MouldError as exc:
        raise MouldError(f"{Path(design_dir) / 'design.json'}: {exc}") from None
    return write_mould(mould, out, picture=picture, on_stage=on_stage)


def markdown(summary: dict) -> str:
    """``mould.md``: the pieces, the checks and how to print and cast."""
    b = summary["balance"]
    lines = [
        f"# Mould for {summary['design']}",
        "",
        f"Valid: **{'yes' if summary['valid'] else 'no'}**. Units: mm, mm^3. Block "
        f"{' x '.join(f'{s:.1f}' for s in summary['block']['size_mm'])} mm, "
        f"cushion {summary['cushion_volume_mm3']:.0f} mm^3, built in {summary['build_time_s']:.1f} s.",
        "",
        "The pieces in the order they come off; each is checked against the cushion and the pieces still in place: "
        "blocked area, of the piece's leading faces; met area, of the faces it would run into.",
        "",
        "| # | piece | release along | volume [mm^3] | watertight | genus | components | release | blocked area "
        "[mm^2] | met area [mm^2] | undercut [mm^3] | mean depth [mm] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for p in summary["pieces"]:
        r = p["release"]
        d = ", ".join(f"{v:.3f}" for v in p["release_direction"])
        lines.append(
            f"| {p['order']} | {p['name']} | ({d}) | {p['volume_mm3']:.0f} | {p['watertight']} | {p['genus']} | "
            f"{p['components']} | {r['status']} | "
            f"{r['blocked_area_mm2']:.1f} | {r['met_area_mm2']:.1f} | {r['undercut_volume_mm3']:.1f} | "
            f"{r['mean_undercut_depth_mm']:.2f} |"
        )
    lines += [
        "",
        f"Volume balance: block {b['block_mm3']:.0f} = cavity (the cushion + {b['cavity_growth_mm3']:.0f}) + pieces + "
        f"void {b['void_mm3']:.0f} (channels, clearance gaps, rib sleeves) "
        f"+ dropped slivers {b['dropped_slivers_mm3']:.2g}, residual {b['residual_mm3']:.3g} mm^3 "
        f"(relative {b['relative_error']:.2e}, tolerance {b['tolerance']:.0e}); largest overlap of two pieces "
        f"{max(b['overlaps_mm3'].values()):.2g} mm^3.",
        "",
        "`clean`: no undercut (volume within boolean noise, blocked area below 1 mm^2); `flex`: the silicone would "
        "have to "
        "bend over an undercut of that mean depth as the piece comes off; `blocked`: deeper than the allowed flex.",
        "",
        "## Print and cast",
        "",
        "* Print each STL in a rigid resin (SLA) or PLA/PETG (FDM, 0.1-0.15 mm layers), the cushion-facing side up "
        "where the printer allows, so supports do not touch the cavity; sand or coat the cavity faces.",
        f"* The mating faces have {summary['settings']['clearance']} mm clearance; raise `--clearance` for a printer "
        "that over-extrudes.",
        "* Spray mould release. Assemble in the reverse of the order above: put the halves together (rib into groove) "
        "upside down on the table, hang the corners and then the keys in the opening by their lips, drop the plug in, "
        "turn "
        "the stack over onto the core (face side down, into its groove), clamp, and pour the silicone into the 'pour' "
        "channel with the vents open; cut the sprue and vents off after curing.",
        "* Demould in the order above: the core comes off downward, the plug upward, then each key and corner toward "
        "the centre and up along its direction (into the room the plug left), then each half upward.",
        "",
    ]
    return "\n".join(lines)


_COLOURS = {
    Piece.CORE: "tab:orange",
    Piece.PLUG: "tab:purple",
    Piece.KEY: "tab:red",
    Piece.CORNER: "tab:olive",
    Piece.LEFT: "tab:blue",
    Piece.RIGHT: "tab:green",
}


def write_picture(mould: Mould, path: Path) -> Path:
    """An exploded view: the cushion (grey) and the pieces moved apart along their release
    directions (the halves also sideways, the ring's pieces outward so they do not hide the
    cushion), each kind in its own colour, cut open at the front."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    lo, hi = np.array(mould.block.bounding_box()[:3]), np.array(mould.block.bounding_box()[3:])
    size = hi - lo
    # Cut off the front quarter (local -y) so the cavity shows.
    cut = lo[1] + 0.3 * size[1]
    lift = {Piece.CORE: 0.6, Piece.PLUG: 2.2, Piece.KEY: 1.2, Piece.CORNER: 1.2, Piece.LEFT: 0.9, Piece.RIGHT: 0.9}
    side = {Piece.LEFT: -0.45 * size[0], Piece.RIGHT: 0.45 * size[0]}
    fig = plt.figure(figsize=(9, 8))
    ax = fig.add_subplot(projection="3d")
    drawn, labelled = [], set()
    for p in mould.pieces:
        d = mould.rotation @ p.direction
        offset = lift[p.piece] * size[2] * np.array([0.0, 0.0, np.sign(d[2])]) + np.array(
            [side.get(p.piece, 0.0), 0.0, 0.0]
        )
        if p.piece in (Piece.KEY, Piece.CORNER):
            offset[:2] -= 0.8 * size[2] * d[:2]  # outward, against the piece's inward direction
        v, t = mesh_of(p.solid.trim_by_plane((0.0, 1.0, 0.0), cut))
        label = p.piece.value if p.piece not in labelled else None
        labelled.add(p.piece)
        drawn.append((v + offset, t, _COLOURS[p.piece], 0.35, label))
    v, t = mould.cushion_mesh
    drawn.append((v, t, "0.35", 1.0, "cushion"))
    for v, t, colour, alpha, label in drawn:
        ax.add_collection3d(Poly3DCollection(v[t], facecolor=colour, edgecolor="none", alpha=alpha, label=label))
    every = np.vstack([d[0] for d in drawn])
    centre, span = 0.5 * (every.min(0) + every.max(0)), 0.5 * (every.max(0) - every.min(0)).max()
    ax.set(
        xlim=(centre[0] - span, centre[0] + span),
        ylim=(centre[1] - span, centre[1] + span),
        zlim=(centre[2] - span, centre[2] + span),
    )
    ax.set_xlabel("e1 [mm]")
    ax.set_ylabel("e2 [mm]")
    ax.set_zlabel("n [mm]")
    ax.view_init(elev=18, azim=-60)
    ax.legend(loc="upper left")
    ax.set_title(
        f"Mould for {mould.design.name}: core (off along -n), plug, keys and corners (off toward the centre), halves "
        "(off along +n)",
        fontsize=9,
    )
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path
