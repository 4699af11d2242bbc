"""Scene loader: shipped scenes load, bad inputs give errors that name the file and the fix."""

import numpy as np
import pytest

from warpmask.commands.placement import scene_face
from warpmask.face.mesh import FaceInputError
from warpmask.io.scene import CushionSource, SceneError, builtin_scenes, load_scene


def test_shipped_scenes_load():
    names = builtin_scenes()
    assert "default" in names
    for name in names:
        scene = load_scene(name)
        assert scene.material.young == pytest.approx(1.11)
        assert scene.resolution.n_t % 2 == 0
    default = load_scene("default")
    assert default.face.headform == "medium" and default.cushion.source is CushionSource.FULL_FACE


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, match",
    [
        ('[face]\nheadform = "medium"\n[cushon]\n', r"unknown table \[cushon\]"),
        ('[face]\nheadform = "medium"\n[material]\nyoungs = 1.0\n', r"unknown key\(s\) youngs in \[material\]"),
        ("[cushion]\n", r"needs a \[face\] table"),
        ('[face]\nheadform = "huge"\n', "use small, medium or large"),
        ('[face]\nheadform = "medium"\npath = "x.ply"\n', "exactly one of"),
        ('[face]\nheadform = "medium"\n[material]\nyoung = 1.11e6\n', "give E in MPa"),
        ('[face]\nheadform = "medium"\n[material]\npoisson = 0.5\n', r"poisson = 0.5 must lie in \[0, 0.5\)"),
        ('[face]\nheadform = "medium"\n[discretisation]\nn_u = 10\n', "n_u must be odd"),
        ('[face]\nheadform = "medium"\n[cushion]\ntemplate = "paper-generic"\n', "needs paper_data"),
        ('[face]\nheadform = "medium"\n[cushion]\ntemplate = "half-face"\n', "use one of nasal, full-face"),
        ('[face]\nheadform = "medium"\n[alignment]\nnormal = [0, 1]\n', "a list of 3 finite numbers"),
        ('[face]\nheadform = "medium"\n[cushion]\nthickness = -3\n', "a positive number"),
        ("[face\n", "not valid TOML"),
        ('[face]\nheadform = "medium"\n[design]\ngradient = "forward"\n', "use adjoint or tape"),
        ('[face]\nheadform = "medium"\n[design]\nsteps = 0\n', "an integer >= 1"),
        ('[face]\nheadform = "medium"\n[design]\nleak_weight = -1.0\n', "must be >= 0"),
        ('[face]\nheadform = "medium"\n[design]\nfree_trajectory = 1\n', "must be true or false"),
        (
            '[face]\nheadform = "medium"\n[expressions]\npaths = ["s.toml"]\nweights = [1.0]\n',
            r"weights must be 2 non-negative numbers",
        ),
    ],
)
def test_malformed_scenes_are_reported_with_the_file(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(SceneError, match=match) as info:
        load_scene(p)
    assert str(p) in str(info.value)


def test_a_missing_expression_face_names_its_file(tmp_path):
    from warpmask.commands.placement import setup_scene

    p = _write(tmp_path, '[face]\nheadform = "medium"\n[expressions]\npaths = ["missing.ply"]\n')
    scene = load_scene(p)
    assert scene.expressions[0][0] == tmp_path / "missing.ply" and scene.face_weight == 1.0
    with pytest.raises((FaceInputError, FileNotFoundError), match="missing.ply"):
        setup_scene(scene)


def test_missing_scene_lists_the_shipped_ones(tmp_path):
    with pytest.raises(SceneError, match="shipped scenes are .*default"):
        load_scene(tmp_path / "nope.toml")


def test_face_file_errors_reach_the_user(tmp_path, faces_dir):
    import trimesh

    src = trimesh.load(faces_dir / "ict_mean_neutral.ply", process=False)
    metres = tmp_path / "metres.ply"
    trimesh.Trimesh(src.vertices * 1e-3, src.faces, process=False).export(metres)
    # Without [face] scale the scan's size says metres: scaled to mm, with a note.
    face = scene_face(load_scene(_write(tmp_path, f'[face]\npath = "{metres.name}"\n')))
    assert face.scale == 1000.0 and "metres.ply" in face.unit_note and "in metres: scaled by 1000" in face.unit_note
    assert np.allclose(face.vertices, src.vertices, atol=1e-3)
    # A scale the scene gives is taken as it is: 1 says millimetres, and the size refutes it.
    scene = load_scene(_write(tmp_path, f'[face]\npath = "{metres.name}"\nscale = 1.0\n', "mm.toml"))
    with pytest.raises(FaceInputError, match="scale by 1000") as info:
        scene_face(scene)
    assert "metres.ply" in str(info.value)
    scene = load_scene(_write(tmp_path, f'[face]\npath = "{metres.name}"\nscale = 1000.0\n', "ok.toml"))
    face = scene_face(scene)
    assert np.allclose(face.vertices, src.vertices, atol=1e-3) and face.unit_note is None
    missing = load_scene(_write(tmp_path, '[face]\npath = "absent.ply"\n', "m.toml"))
    with pytest.raises(FaceInputError, match="absent.ply"):
        scene_face(missing)


def test_data_variable_in_paths(tmp_path, monkeypatch):
    monkeypatch.setenv("WARPMASK_DATA", str(tmp_path))
    scene = load_scene(_write(tmp_path, '[face]\npath = "${WARPMASK_DATA}/f.ply"\n'))
    assert scene.face.path == tmp_path / "f.ply"
    monkeypatch.delenv("WARPMASK_DATA")
    with pytest.raises(SceneError, match="WARPMASK_DATA"):
        load_scene(_write(tmp_path, '[face]\npath = "${WARPMASK_DATA}/f.ply"\n', "t.toml"))
