"""Shared test fixtures: where ../shared is, and skips with a clear reason where it is not."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared"))
FACES = SHARED / "faces"
MODELS_MIRROR = SHARED / "models-src"  # mirror root: sfm/ and mediapipe/
SFM_MIRROR = MODELS_MIRROR / "sfm"
FACEMESH_FILE = MODELS_MIRROR / "mediapipe" / "face_landmark.tflite"
BLAZEFACE_FILE = MODELS_MIRROR / "mediapipe" / "face_detection_full_range.tflite"


def pytest_configure(config):
    """Every test (and the CLI processes tests start) reads model files from the ../shared mirror
    into a private cache, never from the internet, unless the caller chose otherwise."""
    if MODELS_MIRROR.is_dir():
        os.environ.setdefault("FACESYNTH_MIRROR", str(MODELS_MIRROR))
    os.environ.setdefault("FACESYNTH_CACHE", tempfile.mkdtemp(prefix="facesynth-test-cache-"))


def need(path: Path, what: str) -> Path:
    """Skip the calling test unless `path` exists."""
    if not path.exists():
        pytest.skip(f"{what} not found at {path} (set FACESYNTH_SHARED to the shared data folder)")
    return path


@pytest.fixture
def lfw_dir() -> Path:
    return need(FACES / "lfw-view1", "LFW View 1")


@pytest.fixture
def gt_dir() -> Path:
    return need(FACES / "landmarks-gt", "ground-truth landmark images")


@pytest.fixture
def umist_dir() -> Path:
    return need(FACES / "umist", "UMIST pose sweeps")


@pytest.fixture
def facemesh_mirror() -> Path:
    """Skip unless the FaceMesh and BlazeFace models are in the ../shared mirror (the pose model
    needs them)."""
    need(BLAZEFACE_FILE, "MediaPipe BlazeFace mirror")
    return need(FACEMESH_FILE, "MediaPipe FaceMesh mirror")


@pytest.fixture
def sfm_env(tmp_path, monkeypatch) -> Path:
    """Point the model mirror at ../shared and the cache at a fresh temp dir."""
    need(SFM_MIRROR / "sfm_shape_3448.bin", "Surrey Face Model mirror")
    monkeypatch.setenv("FACESYNTH_MIRROR", str(SFM_MIRROR))
    monkeypatch.setenv("FACESYNTH_CACHE", str(tmp_path / "cache"))
    return SFM_MIRROR
