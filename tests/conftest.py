"""Shared pytest fixtures: external data folders (skipped with a message where absent)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import warp as wp

from warpmask.face.landmarks import Landmarks
from warpmask.io.paths import DATA_ENV, data_root

wp.config.log_level = wp.LOG_WARNING

# The external data sits in a folder named `shared` beside the checkout unless WARPMASK_DATA says
# otherwise.
_BESIDE = Path(__file__).resolve().parent.parent.parent / "shared"
if not os.environ.get(DATA_ENV) and _BESIDE.is_dir():
    os.environ[DATA_ENV] = str(_BESIDE)


def _need(sub: str) -> Path:
    root = data_root()
    if root is None or not (root / sub).is_dir():
        pytest.skip(f"external data folder '{sub}' not found (set WARPMASK_DATA to the folder holding it)")
    return root / sub


_DATA_SKIP = "external data folder"
_data_skips = []


def pytest_runtest_logreport(report):
    if report.skipped and _DATA_SKIP in str(report.longrepr):
        _data_skips.append(report.nodeid)


def pytest_sessionfinish(session, exitstatus):
    """Under CI (``CI`` set), a test skipped for want of the shared data fails the run: a green CI
    means the whole suite ran."""
    if os.environ.get("CI") and _data_skips:
        print(
            f"\nCI: {len(_data_skips)} tests skipped because the shared data folder is missing (first: "
            f"{_data_skips[0]}); put it beside the checkout as shared/ or set {DATA_ENV}",
        )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="session")
def faces_dir() -> Path:
    """Folder of real face meshes (mm, +Y up, +Z out of the face, nose tip at the origin)."""
    return _need("faces")


@pytest.fixture(scope="session")
def maskdesign_dir() -> Path:
    """Reference data of the paper's official code (face1, generic cushion, connector)."""
    return _need("maskdesign")


def devices() -> list[str]:
    """Devices to run device-parametrised tests on: CPU always, the first CUDA device where present."""
    out = ["cpu"]
    if wp.is_cuda_available():
        out.append("cuda:0")
    return out


def shared_landmarks(faces_dir: Path, name: str) -> Landmarks:
    """The landmarks listed for face ``name`` in the faces folder's ``landmarks.json`` [mm]."""
    listed = json.loads((faces_dir / "landmarks.json").read_text())["files"][name]["landmarks"]
    return Landmarks.from_mapping({k: v for k, v in listed.items() if Landmarks.ALIASES.get(k, k) in Landmarks.names()})
