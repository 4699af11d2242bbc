"""Templates placed on real faces: the rail hugs the skin, the rest shell is valid."""

from types import SimpleNamespace

import numpy as np
import pytest
from conftest import shared_landmarks

from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import load_face
from warpmask.geometry.sweep import ShellResolution, footprint_crossings
from warpmask.geometry.templates import Alignment, TemplateKind, TemplatePlacementError, place_template, sketch
from warpmask.geometry.tetmesh import tet_volumes
from warpmask.sim.model import ModelBuilder

RES = ShellResolution()
COMPRESSION = 2.0


def _check_placement(face, landmarks, kind):
    query = FaceQuery(face, "cpu")
    design = place_template(kind, query, landmarks, alignment=Alignment(compression=COMPRESSION))
    phi, _, rim = query.signed_distance(design.trajectory(np.arange(400) / 400))
    assert not rim.any()
    # The rail runs `compression` behind the skin: within a few mm of the face everywhere.
    assert np.abs(phi).max() < 4.0, f"{face.name}/{kind.value}: rail up to {np.abs(phi).max():.1f} mm off the skin"
    # Along -n the ridge sits `compression` behind the skin; where the skin slopes away from the
    # coronal plane its distance is shorter.
    assert -COMPRESSION - 0.5 < np.median(phi) < -0.5 * COMPRESSION
    builder = ModelBuilder()
    builder.add_cushion(design, builder.add_face(face))
    model = builder.finalize(resolution=RES, device="cpu")  # raises on inverted or folded shells
    rest = model.rest_numpy(0)
    assert tet_volumes(rest, model.topology.tets).min() > 0.0
    assert footprint_crossings(rest, _tangents(model), RES, design.normal) == 0
    return design


def _tangents(model):
    cp, kp = model.surface.design_arrays(model.designs)
    return model.surface.evaluate(cp, kp, model.sweeps).tangents.numpy()[0]


@pytest.mark.parametrize("kind", list(TemplateKind))
def test_every_template_on_every_shared_face(faces_dir, kind):
    names = sorted(p.stem for p in faces_dir.glob("*.ply"))
    assert len(names) >= 17
    for name in names:
        face = load_face(faces_dir / f"{name}.ply")
        _check_placement(face, shared_landmarks(faces_dir, name), kind)


@pytest.mark.parametrize("kind", list(TemplateKind))
def test_every_template_on_face1_with_detected_landmarks(maskdesign_dir, kind):
    from warpmask.face.landmarks import detect_landmarks

    face = load_face(maskdesign_dir / "data/human_face/face1.obj")
    _check_placement(face, detect_landmarks(face), kind)


#: Landmarks of an average face [mm], for the sketch alone (no mesh).
SKETCH_LANDMARKS = SimpleNamespace(
    nose_tip=[0, 0, 0],
    sellion=[0, 40, -24],
    subnasale=[0, -13, -15],
    mouth_right=[-25, -36, -29],
    mouth_left=[25, -36, -29],
    pogonion=[0, -69, -21],
)


def test_sketch_is_symmetric_clockwise_and_scales_with_the_face():
    lm = SKETCH_LANDMARKS
    for kind in TemplateKind:
        s = sketch(kind, lm, Alignment(), samples=240)
        assert np.allclose(s[1:] * [-1, 1], s[1:][::-1], atol=1e-9)  # mirror symmetric about x = 0
        area = 0.5 * np.sum(s[:, 0] * np.roll(s[:, 1], -1) - np.roll(s[:, 0], -1) * s[:, 1])
        assert area < 0.0  # clockwise seen from +n, so r1 = n x r3 points outward
    big = SimpleNamespace(**{k: 1.2 * np.asarray(v, float) for k, v in vars(lm).items()})
    assert np.allclose(
        sketch(TemplateKind.FULL_FACE, big, Alignment()), 1.2 * sketch(TemplateKind.FULL_FACE, lm, Alignment())
    )
    nasal = np.ptp(sketch(TemplateKind.NASAL, lm, Alignment()), axis=0)
    full = np.ptp(sketch(TemplateKind.FULL_FACE, lm, Alignment()), axis=0)
    total = np.ptp(sketch(TemplateKind.TOTAL_FACE, lm, Alignment()), axis=0)
    assert (nasal < full).all() and (full < total).all()


def test_bad_landmarks_are_reported():
    lm = SimpleNamespace(
        nose_tip=[0, 0, 0],
        sellion=[0, 0, 0],
        subnasale=[0, -13, -15],
        mouth_right=[-25, -36, -29],
        mouth_left=[25, -36, -29],
        pogonion=[0, 0, 0],
    )
    with pytest.raises(TemplatePlacementError, match="sellion-pogonion height"):
        sketch(TemplateKind.FULL_FACE, lm, Alignment())
