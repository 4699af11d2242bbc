"""Builder -> Model -> State: the cushions, faces and material of a fit, on one Warp device.

``ModelBuilder`` collects host data (faces, cushion designs and which face each design sits on);
``finalize`` evaluates every design's rest shell on one shared sampling and topology and returns
a :class:`Model` of fixed device arrays with a leading design axis; ``Model.state()`` gives a
:class:`State` whose positions start at rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import FaceMesh
from warpmask.geometry.cushion import CushionDesign
from warpmask.geometry.sweep import ShellResolution, SweptSurface, footprint_crossings
from warpmask.geometry.tetmesh import ShellGeometryError, ShellTopology, build_topology, checked_topology, tet_volumes
from warpmask.sim.material import Material


@dataclass
class State:
    """Node positions of every design, (D, N) vec3d [mm]."""

    positions: wp.array


@dataclass(kw_only=True)
class Model:
    """Fixed device data of a batch of cushions.

    Attributes
    ----------
    resolution : ShellResolution or None
    topology : ShellTopology or None
        Shared by every design (tets oriented positively on every rest shell); ``None`` for a
        plain tet mesh (:func:`tet_mesh_model`).
    designs : list of CushionDesign (empty for a plain tet mesh)
    sweeps : (D,) int
        Frame-relaxation sweeps of each design.
    rest : wp.array2d(vec3d), (D, N)
        Rest node positions [mm] (float64, the precision of the fit).
    tets : wp.array2d(int32), (M, 4)
    fixed : wp.array(int32), (N,)
        1 for the connector nodes (u = 0 edge), held fixed.
    faces : list of FaceQuery
        Face meshes on the device.
    design_face : (D,) int
        Index into ``faces`` of each design's face.
    face_ids : wp.array(uint64), (D,)
        ``wp.Mesh`` id of each design's face.
    material : Material
    surface : SweptSurface or None
        The evaluator that made ``rest`` (re-used to map design changes to nodes).
    """

    resolution: ShellResolution
    topology: ShellTopology
    designs: list
    sweeps: np.ndarray
    rest: wp.array
    tets: wp.array
    fixed: wp.array
    faces: list
    design_face: np.ndarray
    face_ids: wp.array
    material: Material
    surface: SweptSurface
    device: object = None

    @property
    def design_count(self) -> int:
        return int(self.rest.shape[0])

    @property
    def node_count(self) -> int:
        return int(self.rest.shape[1])

    @property
    def tet_count(self) -> int:
        return int(self.tets.shape[0])

    @property
    def fixed_mask(self) -> np.ndarray:
        """(N,) bool, the fixed nodes."""
        return self.fixed.numpy().astype(bool)

    def rest_numpy(self, design: int = 0) -> np.ndarray:
        """Rest nodes of one design, (N, 3) float64 [mm]."""
        return self.rest.numpy()[design].astype(np.float64)

    def state(self, *, requires_grad: bool = False) -> State:
        """A state at rest."""
        return State(positions=wp.clone(self.rest, requires_grad=requires_grad))


@dataclass
class ModelBuilder:
    """Collects faces and cushion designs; :meth:`finalize` makes the :class:`Model`."""

    faces: list = field(default_factory=list)
    designs: list = field(default_factory=list)
    design_face: list = field(default_factory=list)

    def add_face(self, face: FaceMesh) -> int:
        """Add a face mesh; returns its index."""
        self.faces.append(face)
        return len(self.faces) - 1

    def add_cushion(self, design: CushionDesign, face: int = 0) -> int:
        """Add a cushion design on face ``face``; returns its design index."""
        if not 0 <= face < len(self.faces):
            raise ValueError(f"{design.name}: face index {face} out of range (add the face first)")
        self.designs.append(design)
        self.design_face.append(face)
        return len(self.designs) - 1

    def finalize(
        self, *, resolution: ShellResolution = ShellResolution(), material: Material = Material(), device=None
    ) -> Model:
        """Evaluate the rest shells on ``device`` and check them.

        Raises :class:`~warpmask.geometry.tetmesh.ShellGeometryError` naming the design and the worst tet
        when a rest shell has an inverted tet or folds over itself.
        """
        if not self.designs:
            raise ValueError("ModelBuilder.finalize: add at least one cushion")
        device = wp.get_device(device)
        surface = SweptSurface.for_design(self.designs[0], resolution, device)
        topology = build_topology(resolution)
        sweeps = np.array(
            [
                surface.relaxation_sweeps(d, topology.tets)
                if d.sweeps_at(resolution.n_t) is None
                else d.sweeps_at(resolution.n_t)
                for d in self.designs
            ],
            dtype=np.int32,
        )
        cp, kp = surface.design_arrays(self.designs)
        out = surface.evaluate(cp, kp, sweeps)
        rest = out.nodes
        rest_np = rest.numpy()
        tangents = out.tangents.numpy()
        for d, design in enumerate(self.designs):
            if footprint_crossings(rest_np[d], tangents[d], resolution, design.normal):
                raise ShellGeometryError(f"{design.name}: the rest shell folds over itself (profile planes cross)")
            checked = checked_topology(rest_np[d], topology, name=design.name)
            if d == 0:
                topology = checked
            elif tet_volumes(rest_np[d], topology.tets).min() <= 0.0:
                raise ShellGeometryError(
                    f"{design.name}: its trajectory runs the other way round than {self.designs[0].name}'s; "
                    "designs of one batch must share the orientation"
                )
        queries = [FaceQuery(f, device) for f in self.faces]
        return Model(
            resolution=resolution,
            topology=topology,
            designs=list(self.designs),
            sweeps=sweeps,
            rest=rest,
            tets=wp.array(topology.tets, dtype=wp.int32, device=device),
            fixed=wp.array(topology.fixed.astype(np.int32), dtype=wp.int32, device=device),
            faces=queries,
            design_face=np.array(self.design_face, dtype=np.int64),
            face_ids=wp.array([queries[i].mesh.id for i in self.design_face], dtype=wp.uint64, device=device),
            material=material,
            surface=surface,
            device=device,
        )


def tet_mesh_model(
    nodes: np.ndarray,
    tets: np.ndarray,
    fixed: np.ndarray,
    face: FaceMesh,
    *,
    material: Material = Material(),
    device=None,
) -> Model:
    """A :class:`Model` of one plain tet mesh (not a swept cushion) pressed onto ``face``.

    Parameters
    ----------
    nodes : (N, 3) float
        Rest positions [mm].
    tets : (M, 4) int
        Positively oriented tets.
    fixed : (N,) bool
        Nodes held fixed.
    face : FaceMesh
        The rigid obstacle.
    """
    device = wp.get_device(device)
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int32)
    if not np.isfinite(nodes).all():
        raise ShellGeometryError(
            f"tet_mesh_model: {int((~np.isfinite(nodes)).any(axis=1).sum())} rest nodes are NaN or inf"
        )
    vol = tet_volumes(nodes, tets)
    if vol.min() <= 0.0:
        worst = int(np.argmin(vol))
        raise ShellGeometryError(
            f"tet_mesh_model: {int((vol <= 0).sum())} of {vol.size} tets are inverted or flat; the worst is "
            f"tet {worst} (nodes {tets[worst].tolist()}) with volume {vol[worst]:.3g} mm^3; orient every tet positively"
        )
    query = FaceQuery(face, device)
    return Model(
        resolution=None,
        topology=None,
        designs=[],
        sweeps=np.zeros(1, dtype=np.int32),
        rest=wp.array(nodes[None], dtype=wp.vec3d, device=device),
        tets=wp.array(tets, dtype=wp.int32, device=device),
        fixed=wp.array(np.asarray(fixed, dtype=np.int32), dtype=wp.int32, device=device),
        faces=[query],
        design_face=np.zeros(1, dtype=np.int64),
        face_ids=wp.array([query.mesh.id], dtype=wp.uint64, device=device),
        material=material,
        surface=None,
        device=device,
    )
