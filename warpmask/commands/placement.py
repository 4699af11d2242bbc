"""From a scene to a model: load or build the face, find its landmarks, place the cushion.

This is the one place that turns a :class:`~warpmask.io.scene.Scene` into the objects the solvers
use; the CLI and the tests go through it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from warpmask.face.distance import FaceQuery
from warpmask.face.headform import HeadformSize, make_headform
from warpmask.face.landmarks import LandmarkError, Landmarks, detect_landmarks
from warpmask.face.mesh import FaceMesh, load_face
from warpmask.face.model_fit import fit_face_model, load_face_model
from warpmask.face.orientation import orient_face
from warpmask.geometry.cushion import CushionDesign
from warpmask.geometry.templates import CushionSize, TemplatePlacementError, place_template
from warpmask.geometry.tetmesh import ShellGeometryError
from warpmask.io import maskdesign
from warpmask.io.scene import LANDMARK_NAMES, CushionSource, Scene, SceneError
from warpmask.sim.model import Model, ModelBuilder


class LandmarkSource(Enum):
    """Where the landmarks the template was placed through came from."""

    NONE = "none"  # the scene gives every landmark, or its cushion is given or not a template
    SCAN = "scan"
    SMOOTHED = "smoothed copy"
    FACE_MODEL = "face model"


@dataclass(kw_only=True)
class SceneSetup:
    """Everything a scene resolves to."""

    scene: Scene
    face: FaceMesh
    landmarks: Landmarks | None
    design: CushionDesign
    model: Model
    faces: list = field(default_factory=list)  # every face of the model: [face] and the expressions
    expression_weights: tuple = (1.0,)  # one per face
    landmark_source: LandmarkSource = LandmarkSource.NONE

    def placed(self) -> "ScenePlacement":
        """The faces, landmarks and placed cushion of this set-up, without its model."""
        return ScenePlacement(
            scene=self.scene,
            face=self.face,
            landmarks=self.landmarks,
            design=self.design,
            faces=self.faces,
            expression_weights=self.expression_weights,
            landmark_source=self.landmark_source,
        )


def turns_scan(scene: Scene) -> bool:
    """Whether the scene's scan is turned into the head frame where it is far off it
    (:func:`warpmask.face.orientation.orient_face`): a scan file with ``orientation = "auto"``,
    a template cushion (the paper's cushions are in the paper face's own frame), and neither
    landmarks nor an [alignment] frame given (those are in the file's frame)."""
    a = scene.alignment
    return (
        scene.face.path is not None
        and scene.face.orientation == "auto"
        and scene.cushion.source.template is not None
        and not scene.face.landmarks
        and np.allclose(a.normal, (0.0, 0.0, 1.0))
        and np.allclose(a.up, (0.0, 1.0, 0.0))
    )


def scene_face(scene: Scene, *, device=None) -> FaceMesh:
    """The scene's face mesh [mm], scaled, turned (:func:`turns_scan`) and offset as the scene says."""
    spec = scene.face
    if spec.headform is not None:
        face = make_headform(HeadformSize[spec.headform.upper()])
    else:
        face = load_face(spec.path, scale=spec.scale)
    if turns_scan(scene):
        face = orient_face(face, device=device)
    if any(spec.offset):
        face = face.translated(np.asarray(spec.offset))
    return face


def scene_landmarks(scene: Scene, face: FaceMesh) -> Landmarks:
    """Landmarks from the scene where given, detected from the face for the rest."""
    given = scene.face.landmarks
    if set(given) == set(LANDMARK_NAMES):
        return Landmarks.from_mapping(given)
    detected = detect_landmarks(face, forward=scene.alignment.normal, up=scene.alignment.up).to_mapping()
    detected.update({k: np.asarray(v, dtype=np.float64) for k, v in given.items()})
    return Landmarks.from_mapping(detected)


SMOOTHING_ITERATIONS = (10, 40)  # Taubin steps of the copies a noisy scan's landmarks are read from, in turn
#: A scan whose roughness (:attr:`FaceMesh.roughness`) is at least ROUGH_MM and ROUGH_PER_EDGE of its
#: median edge is noisy (about 1 mm, as a phone's depth scan): a cushion pressed on it meets
#: bumps that are not skin, and its fit may not converge, so the contact surface is its first
#: smoothed copy.  0.5 mm of noise on the shared faces stays below (0.5 mm, 0.11-0.18 of an edge),
#: and so does MediaPipe's coarse clean mesh (0.77 mm, 0.10 of an edge).
ROUGH_MM = 0.75
ROUGH_PER_EDGE = 0.15


def denoised(face: FaceMesh) -> FaceMesh:
    """``face``, or where it is rough (:data:`ROUGH_MM`) its copy smoothed by the first of
    :data:`SMOOTHING_ITERATIONS` with a ``surface_note`` saying so and how far the copy moved."""
    rough, edge = face.roughness, float(np.median(face.edge_lengths))
    if rough < ROUGH_MM or rough < ROUGH_PER_EDGE * edge:
        return face
    iterations = SMOOTHING_ITERATIONS[0]
    copy = smoothed(face, iterations)
    moved = np.linalg.norm(copy.vertices - face.vertices, axis=1)
    note = (
        f"{face.source or face.name}: the scan is rough (its vertices lie {rough:.2f} mm off their neighbours' mean, "
        f"{rough / edge:.2f} of its median edge: measurement noise); the cushion is pressed on a copy smoothed by "
        f"{iterations} Taubin iterations (its vertices moved {np.median(moved):.2f} mm median, {moved.max():.2f} mm "
        "at most)"
    )
    return replace(copy, surface_note=note)


def smoothed(face: FaceMesh, iterations: int) -> FaceMesh:
    """A copy of ``face`` smoothed by ``iterations`` Taubin steps (volume-preserving, so the copy
    does not shrink as a Laplacian one would)."""
    import trimesh

    mesh = trimesh.Trimesh(face.vertices, face.triangles, process=False)
    trimesh.smoothing.filter_taubin(mesh, iterations=iterations)
    return replace(face, vertices=np.asarray(mesh.vertices, dtype=np.float64), triangles=face.triangles.copy())


def reads_landmarks(scene: Scene) -> bool:
    """Whether the scene's cushion is a template placed through landmarks read from the scan (some
    not given by the scene)."""
    return scene.cushion.source.template is not None and set(scene.face.landmarks) != set(LANDMARK_NAMES)


def _model(placed: "ScenePlacement", device) -> Model:
    builder = ModelBuilder()
    for f in placed.faces:
        builder.add_cushion(placed.design, builder.add_face(f))
    return builder.finalize(resolution=placed.scene.resolution, material=placed.scene.material, device=device)


PLACEMENT_ERRORS = (LandmarkError, TemplatePlacementError, ShellGeometryError)  # what reading them again may mend


def _placed_again(scene: Scene, face: FaceMesh, device) -> tuple:
    """The landmarks, the placed template, how they were read and their :class:`LandmarkSource`,
    from the first of these through which the template can be placed: the lightly smoothed copy of
    ``face``, the scene's face model fitted to it (where given), the heavily smoothed copy
    (:data:`SMOOTHING_ITERATIONS`); raises the last one's error where none can."""
    light, heavy = SMOOTHING_ITERATIONS

    def from_copy(iterations):
        landmarks, design = _placed_template(scene, smoothed(face, iterations), device)
        return (
            landmarks,
            design,
            (
                f"the landmarks and the template's trajectory were read from a smoothed copy of the scan ({iterations} "
                "Taubin iterations)"
            ),
            LandmarkSource.SMOOTHED,
        )

    readers = [lambda: from_copy(light)]
    if scene.face.landmark_model is not None:  # before the heavy copy, which flattens a pursed mouth
        readers.append(lambda: _placed_by_model(scene, face, device))
    readers.append(lambda: from_copy(heavy))
    for read in readers:
        try:
            return read()
        except PLACEMENT_ERRORS as exc:
            error = exc
    raise error


def _placed_template(scene: Scene, face: FaceMesh, device, landmarks: Landmarks | None = None) -> tuple:
    """The landmarks of ``face`` (read from it unless given) and the scene's template placed on it."""
    spec = scene.cushion
    landmarks = scene_landmarks(scene, face) if landmarks is None else landmarks
    design = place_template(
        spec.source.template,
        FaceQuery(face, device),
        landmarks,
        alignment=scene.alignment,
        control_count=spec.control_count,
        key_count=spec.key_count,
        thickness=spec.thickness,
    )
    return landmarks, design


def _placed_by_model(scene: Scene, face: FaceMesh, device) -> tuple:
    """The landmarks read from the scene's face model fitted to ``face`` (those the scene gives
    kept), the template placed through them, the fit's note and :attr:`LandmarkSource.FACE_MODEL`."""
    model = load_face_model(scene.face.landmark_model, scene.face.landmark_expressions)
    fit = fit_face_model(model, face, forward=scene.alignment.normal, up=scene.alignment.up, device=device)
    read = fit.landmarks.to_mapping()
    read.update({k: np.asarray(v, dtype=np.float64) for k, v in scene.face.landmarks.items()})
    return (
        *_placed_template(scene, face, device, Landmarks.from_mapping(read)),
        f"the landmarks were read from {fit.note(model)}",
        LandmarkSource.FACE_MODEL,
    )


@dataclass(kw_only=True)
class ScenePlacement:
    """A scene's faces, landmarks and placed cushion, before any model is built."""

    scene: Scene
    face: FaceMesh
    landmarks: Landmarks | None
    design: CushionDesign
    faces: list  # [face] and the expressions
    expression_weights: tuple
    landmark_source: LandmarkSource = LandmarkSource.NONE


def place_scene(
    scene: Scene,
    *,
    device=None,
    design: CushionDesign | None = None,
    smooth_reason: str | None = None,
    model_reason: str | None = None,
) -> ScenePlacement:
    """Load the scene's faces, find the landmarks and place the cushion (no model yet).

    ``design`` replaces the scene's initial cushion (e.g. an optimised one, to re-evaluate or to
    go on optimising it).  The same cushion sits on every face of ``[expressions]``.  A template's
    landmarks that cannot be read from the scan, or through which the template cannot be placed,
    are read again from a smoothed copy of it or the scene's face model (:func:`_placed_again`),
    with a ``landmark_note`` on the face; ``smooth_reason`` (why) reads them again from the start,
    ``model_reason`` (why) through the scene's face model alone.
    """
    face = denoised(scene_face(scene, device=device))
    extra = [denoised(load_face(path, scale=scene.face.scale)) for path, _ in scene.expressions]
    if face.rotation is not None:  # the same person's other scans, in the same file frame
        extra = [replace(f, vertices=f.vertices @ face.rotation.T, rotation=face.rotation) for f in extra]
    if any(scene.face.offset):
        extra = [f.translated(np.asarray(scene.face.offset)) for f in extra]
    spec = scene.cushion
    landmarks = None
    given = design
    source = LandmarkSource.NONE
    if spec.source.template is not None and model_reason is not None:
        landmarks, design, how, source = _placed_by_model(scene, face, device)
        face = replace(face, landmark_note=f"{face.source or face.name}: {model_reason}; {how} instead")
    elif spec.source.template is not None:
        reason = smooth_reason
        if reason is None:
            try:
                landmarks, design = _placed_template(scene, face, device)
                source = LandmarkSource.SCAN if reads_landmarks(scene) else LandmarkSource.NONE
            except PLACEMENT_ERRORS as exc:
                if not reads_landmarks(scene):
                    raise  # the scene gave every landmark: nothing to read again
                reason = exc
        if reason is not None:
            # A noisy scan (0.5-1 mm, as a phone's) breaks the midline profile the landmarks
            # are read from, or makes the trajectory through them too wiggly to sweep: they are
            # read again from a smoothed copy (the contact keeps the scan as it is); an open or
            # pursed mouth breaks it too, and then a face model fitted to the scan reads them.
            try:
                landmarks, design, how, source = _placed_again(scene, face, device)
            except PLACEMENT_ERRORS:
                if smooth_reason is None:
                    raise reason from None  # the scan's own error says what is wrong with it
                raise
            face = replace(
                face,
                landmark_note=(f"{face.source or face.name}: {reason}; {how} instead"),
            )
    else:
        data = maskdesign.MaskdesignData.from_root(spec.paper_data)
        query = FaceQuery(face, device)
        if spec.source is CushionSource.PAPER_GENERIC:
            design = maskdesign.generic_cushion(data.root, thickness=spec.thickness)
        else:
            # The rail is projected onto the face as scanned ...
            design = maskdesign.initial_custom_design(data.root, query, keys=spec.key_count, thickness=spec.thickness)
        # ... and, as in the paper's code, the face used for contact is pressed toward the
        # connector by a quarter of the rim's gap: that gap is the cushion's initial squeeze.
        push = maskdesign.face_push(query, maskdesign.read_boundary(data.outside_boundary))
        face = face.translated(np.array([0.0, 0.0, push]))
        extra = [f.translated(np.array([0.0, 0.0, push])) for f in extra]
    if given is not None:
        design, source = given, LandmarkSource.NONE
    if not np.allclose(design.normal, np.asarray(scene.alignment.normal) / np.linalg.norm(scene.alignment.normal)):
        raise SceneError(f"{scene.source}: the cushion's coronal normal differs from [alignment] normal")
    weights = (scene.face_weight, *(w for _, w in scene.expressions))
    return ScenePlacement(
        scene=scene,
        face=face,
        landmarks=landmarks,
        design=design,
        faces=[face, *extra],
        expression_weights=weights,
        landmark_source=source,
    )


def setup_scene(scene: Scene, *, device=None, design: CushionDesign | None = None) -> SceneSetup:
    """Resolve a scene into its faces, landmarks, cushion design and model (see :func:`place_scene`)."""
    placed = place_scene(scene, device=device, design=design)
    try:
        model = _model(placed, device)
    except ShellGeometryError as exc:
        # The template placed through the scan's own landmarks cannot be swept into a shell (a
        # noisy scan's trajectory, too wiggly): placed again through the smoothed copy's.
        if design is not None or not reads_landmarks(scene) or placed.face.landmark_note:
            raise
        placed = place_scene(scene, device=device, smooth_reason=str(exc))
        model = _model(placed, device)
    return _setup_of(placed, model)


def with_model(setup: SceneSetup, device=None) -> SceneSetup:
    """``setup`` (one a batch made without a model) with its own model built on ``device``."""
    return _built(setup.placed(), device)


def with_design(setup: SceneSetup, design: CushionDesign) -> SceneSetup:
    """``setup`` with ``design`` as its cushion, on the same faces, and its model built again.  The
    landmarks and their notes stay; the cushion is now a given one (:attr:`LandmarkSource.NONE`),
    so a failed start is never placed again over it (that would drop a chosen placement or a
    strap's frame offset)."""
    return _built(replace(setup.placed(), design=design, landmark_source=LandmarkSource.NONE), setup.model.device)


def resized(setup: SceneSetup, size: CushionSize) -> SceneSetup:
    """``setup``'s template in another size (``[alignment] size``), placed through the same
    landmarks on the same faces: they are not read again, so landmarks read through a smoothed
    copy or the face model (and their notes) carry over."""
    scene = replace(setup.scene, alignment=replace(setup.scene.alignment, size=size))
    if scene.cushion.source.template is None or setup.landmarks is None:
        raise SceneError(f"{scene.source}: only a template placed through landmarks comes in sizes")
    _, design = _placed_template(scene, setup.face, setup.model.device, setup.landmarks)
    return _built(replace(setup.placed(), scene=scene, design=design), setup.model.device)


def placed_through_model(setup: SceneSetup, start_error: str, *, device=None) -> SceneSetup | None:
    """``setup`` placed again through the landmarks of the scene's face model fitted to the scan,
    where its template was placed through landmarks read from the scan and the scene names a face
    model; None where not, or where the model's landmarks cannot place it either.  ``start_error``
    (why its initial design cannot be evaluated: e.g. a fit that did not converge, a flap's edge
    caught in a crease the profile misplaced) goes into the face's ``landmark_note``.  Without a
    ``setup.model`` (a batch builds one model for all its faces) none is built."""
    if setup.scene.face.landmark_model is None or setup.landmark_source not in (
        LandmarkSource.SCAN,
        LandmarkSource.SMOOTHED,
    ):
        return None
    try:
        reason = f"the cushion placed through the landmarks read from the scan cannot start the design ({start_error})"
        placed = place_scene(setup.scene, device=device, model_reason=reason)
        model = None if setup.model is None else _model(placed, device)
    except PLACEMENT_ERRORS:
        return None
    return _setup_of(placed, model)


def _built(placed: ScenePlacement, device) -> SceneSetup:
    """The set-up of ``placed`` with its model built on ``device``."""
    return _setup_of(placed, _model(placed, device))


def _setup_of(placed: ScenePlacement, model: Model | None) -> SceneSetup:
    return SceneSetup(
        scene=placed.scene,
        face=placed.face,
        landmarks=placed.landmarks,
        design=placed.design,
        model=model,
        faces=placed.faces,
        expression_weights=placed.expression_weights,
        landmark_source=placed.landmark_source,
    )


UNDER_CUSHION_MM = 3.0  # a scan's rim this close to the cushion's rest shell lies under it


def missing_skin_note(face: FaceMesh, nodes: np.ndarray) -> str | None:
    """Where the scan ``face`` ends under the cushion (a rim of it within :data:`UNDER_CUSHION_MM`
    of the rest ``nodes`` (N, 3) [mm]: a hole the scanner left, or its edge), one line saying so
    and the fix; None where the skin under the cushion is whole.  Said where a fit fails: a
    cushion pressed over missing skin has nothing to rest on there, and its edge catches on the
    hole's rim."""
    found = []
    for k, rim in enumerate(face.rims):
        p = face.vertices[rim.vertices]
        gap = np.full(len(p), np.inf)
        for chunk in np.array_split(np.arange(len(nodes)), max(1, len(nodes) // 2048)):
            gap = np.minimum(gap, np.linalg.norm(p[:, None, :] - nodes[None, chunk, :], axis=2).min(axis=1))
        if gap.min() < UNDER_CUSHION_MM:
            what = "its edge" if k == 0 else f"a hole about {rim.extent:.0f} mm across"
            at = ", ".join(f"{c:.0f}" for c in p[np.argmin(gap)])
            found.append(f"{what} (at {at} mm)")
    if not found:
        return None
    return (
        f"{face.source or face.name}: the scan ends under the cushion: {'; '.join(found)} lies within "
        f"{UNDER_CUSHION_MM:g} mm of its rest shell, and a cushion cannot press on skin the scan lacks; fill the hole "
        "or scan that region again"
    )
