"""Files for fabrication and for other tools: cushion surface, watertight shell, tet mesh.

Every file is written atomically (to a temporary name, then renamed), so an interrupted run never
leaves a truncated file behind.  Coordinates in every file are millimetres.

Tet mesh ``.npz`` (``write_tetmesh``), arrays:

========================  ===========  =================================================
``nodes``                 (N, 3) f8    rest node positions [mm], id (k n_t + j) n_u + i
``tets``                  (M, 4) i4    node ids, positively oriented
``node_ijk``              (N, 3) i4    sample index (i: u, j: t, k: h) of every node
``fixed``                 (N,) bool    connector nodes (u = 0 edge), fixed in the fit
``surface_grid``          (n_t, n_u)   node ids of the contact surface k = 0
``contact_faces``         (C, 3) i4    triangles of the contact surface, outward
``boundary_faces``        (B, 3) i4    closed boundary of the shell, outward
``resolution``            (3,) i4      n_u, n_t, n_h
``thickness_mm``          ()  f8       shell thickness
========================  ===========  =================================================
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from warpmask.geometry.cushion import CushionDesign
from warpmask.geometry.sweep import EXPORT_RESOLUTION, ShellResolution, SweptSurface
from warpmask.geometry.tetmesh import ShellTopology, build_topology, checked_topology

MESH_FORMATS = ("stl", "ply", "obj")


def atomic_write(path: Path, write) -> Path:
    """Call ``write(tmp_path)`` and move the result to ``path`` in one rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray, *, watertight: bool = False) -> Path:
    """Write a triangle mesh [mm] as STL, PLY or OBJ (by the suffix).

    ``watertight=True`` checks, with trimesh, that the mesh is closed and consistently wound
    before writing; a failure raises ``ValueError``.
    """
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise ValueError(f"{path}: unknown mesh format {fmt!r}; use one of {', '.join(MESH_FORMATS)}")
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    mesh.remove_unreferenced_vertices()
    if watertight and not (mesh.is_watertight and mesh.is_winding_consistent):
        raise ValueError(f"{path}: the shell is not watertight; it cannot be exported for fabrication")
    return atomic_write(path, lambda tmp: mesh.export(tmp, file_type=fmt))


def write_deformed(path: Path, positions: np.ndarray, triangles: np.ndarray, pressure: np.ndarray) -> Path:
    """The deformed shell as a PLY: node positions (N, 3) [mm], its boundary triangles (B, 3) and
    a per-vertex ``pressure`` [MPa] attribute (N,), every node kept so ids match the tet mesh's."""
    shell = trimesh.Trimesh(np.asarray(positions, dtype=np.float64), np.asarray(triangles), process=False)
    shell.vertex_attributes["pressure"] = np.asarray(pressure)
    return atomic_write(Path(path), lambda tmp: shell.export(tmp, file_type="ply", include_attributes=True))


def write_tetmesh(path: Path, nodes: np.ndarray, topology: ShellTopology, thickness: float) -> Path:
    """Write the tet mesh as ``.npz`` (arrays in the module docstring)."""
    res = topology.resolution

    def write(tmp: Path):
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                nodes=np.asarray(nodes, dtype=np.float64),
                tets=topology.tets.astype(np.int32),
                node_ijk=topology.node_ijk.astype(np.int32),
                fixed=topology.fixed.astype(bool),
                surface_grid=topology.surface_grid.astype(np.int32),
                contact_faces=topology.contact_faces.astype(np.int32),
                boundary_faces=topology.boundary_faces.astype(np.int32),
                resolution=np.array([res.n_u, res.n_t, res.n_h], dtype=np.int32),
                thickness_mm=np.float64(thickness),
            )

    return atomic_write(Path(path), write)


def shell_nodes(
    design: CushionDesign, resolution: ShellResolution = EXPORT_RESOLUTION, device=None
) -> tuple[np.ndarray, np.ndarray, ShellTopology]:
    """The rest shell of ``design`` sampled at ``resolution``: nodes (N, 3) [mm], unit surface
    normals (N, 3) and the topology oriented positively on the nodes (the shell the exporter
    writes).  Raises :class:`ShellGeometryError` when a rest tet is inverted."""
    topology = build_topology(resolution)
    surface = SweptSurface.for_design(design, resolution, device)
    # A design that carries its frames (an optimised one) is built with the same frames.
    sweeps = design.sweeps_at(resolution.n_t)
    nodes, normals, _ = surface.evaluate_design(
        design, sweeps=surface.relaxation_sweeps(design, topology.tets) if sweeps is None else sweeps
    )
    return nodes, normals, checked_topology(nodes, topology, name=design.name)


def export_cushion(
    design: CushionDesign,
    out_dir: Path,
    *,
    formats=("stl",),
    resolution: ShellResolution = EXPORT_RESOLUTION,
    device=None,
    stem: str = "cushion",
) -> dict:
    """Write the cushion surface (h = 0) and its closed shell, sampled at ``resolution``.

    Returns a mapping ``{"surface.<fmt>": path, "shell.<fmt>": path}``.
    """
    nodes, _, topology = shell_nodes(design, resolution, device)
    return write_shell_meshes(nodes, topology, out_dir, formats=formats, stem=stem)


def write_shell_meshes(nodes: np.ndarray, topology, out_dir: Path, *, formats=("stl",), stem: str = "cushion") -> dict:
    """:func:`export_cushion`'s files from a shell already sampled (:func:`shell_nodes`: nodes
    (N, 3) [mm] and the topology); host work only, so a writer thread can run it."""
    out = {}
    for fmt in formats:
        out[f"surface.{fmt}"] = write_mesh(Path(out_dir) / f"{stem}_surface.{fmt}", nodes, topology.contact_faces)
        out[f"shell.{fmt}"] = write_mesh(
            Path(out_dir) / f"{stem}_shell.{fmt}", nodes, topology.boundary_faces, watertight=True
        )
    return out
