"""USD stages of a fit or a design (imported only when a USD record is asked for).

One stage, ``metersPerUnit = 0.001`` (millimetres), up axis +Y, one time code per optimisation
step (``timeCodesPerSecond`` = 4: four steps a second when played).  Prims (``{P}`` is empty for
one face and ``/Expression_k`` for design k of several)::

    /World                          Xform, the default prim
    /World{P}/Face                  Mesh, the face scan
    /World{P}/Cushion/Rest          Mesh, rest shell, points time-sampled per step
    /World{P}/Cushion/Deformed      Mesh, equilibrium shell, points, extent, primvars:pressure
                                    [MPa] (vertex, float) and primvars:displayColor (vertex,
                                    the fixed pressure colour scale of :mod:`warpmask.records.frame`)
                                    time-sampled per step; with [therapy] also
                                    warpmask:sealMargin [cmH2O] (float per profile)
    /World{P}/Cushion/Connector     Points, the fixed connector nodes

The stage is written again (atomically) after every step, so an interrupted design keeps the
steps done so far.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from warpmask.io.export import atomic_write
from warpmask.records.frame import FACE_COLOUR, REST_COLOUR, Recorder, RecordFrame, RecordScene, pressure_colours

TIME_CODES_PER_SECOND = 4.0


class UsdRecorder(Recorder):
    def __init__(self, path: Path):
        self.path = Path(path)
        self.stage = Usd.Stage.CreateInMemory()
        self.scene: RecordScene | None = None
        self.last = 0

    def begin(self, scene: RecordScene) -> None:
        self.scene = scene
        stage = self.stage
        UsdGeom.SetStageMetersPerUnit(stage, 0.001)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        stage.SetTimeCodesPerSecond(TIME_CODES_PER_SECOND)
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(0)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        stage.GetRootLayer().documentation = scene.legend()
        for d, (name, vertices, triangles) in enumerate(scene.faces):
            root = self._root(d)
            face = UsdGeom.Mesh.Define(stage, f"{root}/Face")
            _static_mesh(face, vertices, triangles, FACE_COLOUR)
            face.GetPrim().SetDocumentation(f"face scan {name} [mm]")
            UsdGeom.Xform.Define(stage, f"{root}/Cushion")
            for leaf in ("Rest", "Deformed"):
                _triangles(UsdGeom.Mesh.Define(stage, f"{root}/Cushion/{leaf}"), scene.triangles)
            rest = UsdGeom.Mesh.Get(stage, f"{root}/Cushion/Rest")
            rest.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
                Vt.Vec3fArray([Gf.Vec3f(*(REST_COLOUR / 255.0))])
            )
            deformed = UsdGeom.Mesh.Get(stage, f"{root}/Cushion/Deformed")
            deformed.GetPrim().SetDocumentation(
                f"equilibrium shell; displayColor: contact pressure 0..{scene.pressure_scale:g} MPa (viridis, grey = "
                "no contact)"
            )
            api = UsdGeom.PrimvarsAPI(deformed)
            api.CreatePrimvar(
                "pressure", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex
            ).GetAttr().SetDocumentation("contact pressure [MPa]")
            deformed.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
            connector = UsdGeom.Points.Define(stage, f"{root}/Cushion/Connector")
            connector.CreatePointsAttr(_vec3f(scene.connector))
            connector.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(len(scene.connector), 0.6, dtype=np.float32)))
            connector.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
            connector.CreateExtentAttr(_extent(scene.connector, pad=0.3))
            connector.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
                Vt.Vec3fArray([Gf.Vec3f(0.86, 0.16, 0.16)])
            )

    def step(self, frame: RecordFrame) -> None:
        scene, stage = self.scene, self.stage
        t = Usd.TimeCode(float(frame.step))
        v = scene.vertices
        for d in range(scene.design_count):
            root = self._root(d)
            rest = UsdGeom.Mesh.Get(stage, f"{root}/Cushion/Rest")
            rest.GetPointsAttr().Set(_vec3f(frame.rest[d][v]), t)
            rest.GetExtentAttr().Set(_extent(frame.rest[d][v]), t)
            deformed = UsdGeom.Mesh.Get(stage, f"{root}/Cushion/Deformed")
            deformed.GetPointsAttr().Set(_vec3f(frame.deformed[d][v]), t)
            deformed.GetExtentAttr().Set(_extent(frame.deformed[d][v]), t)
            pressure = frame.pressure[d][v]
            UsdGeom.PrimvarsAPI(deformed).GetPrimvar("pressure").Set(
                Vt.FloatArray.FromNumpy(pressure.astype(np.float32)), t
            )
            colours = pressure_colours(pressure, scene.pressure_scale).astype(np.float32) / 255.0
            deformed.GetDisplayColorPrimvar().Set(_vec3f(colours), t)
            if frame.seal_margin is not None:
                attr = deformed.GetPrim().CreateAttribute("warpmask:sealMargin", Sdf.ValueTypeNames.FloatArray)
                attr.SetDocumentation(
                    "seal margin per profile along the trajectory [cmH2O]: peak contact pressure - air pressure (< 0 "
                    "leaks)"
                )
                attr.Set(Vt.FloatArray.FromNumpy(frame.seal_margin[d].astype(np.float32)), t)
        self.last = max(self.last, frame.step)
        stage.SetEndTimeCode(self.last)
        self._save()

    def close(self) -> dict:
        self._save()
        return {"usd": str(self.path)}

    def _root(self, design: int) -> str:
        p = self.scene.prefix(design)
        return "/World" if not p else f"/World/{p.capitalize()}"

    def _save(self) -> None:
        atomic_write(self.path, lambda tmp: self.stage.GetRootLayer().Export(str(tmp)))


def _vec3f(a: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32))


def _extent(points: np.ndarray, pad: float = 0.0) -> Vt.Vec3fArray:
    return _vec3f(np.stack([points.min(axis=0) - pad, points.max(axis=0) + pad]))


def _triangles(mesh, triangles: np.ndarray) -> None:
    """A polygonal (not subdivided) triangle mesh's topology, counter-clockwise from outside."""
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(triangles), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(triangles, dtype=np.int32).ravel()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)


def _static_mesh(mesh, vertices: np.ndarray, triangles: np.ndarray, colour: np.ndarray) -> None:
    mesh.CreatePointsAttr(_vec3f(vertices))
    mesh.CreateExtentAttr(_extent(vertices))
    _triangles(mesh, triangles)
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*(colour / 255.0))]))
