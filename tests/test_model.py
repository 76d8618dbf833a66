"""Model source: cache, sha256 verification, mirrors, no-network message; SFM loading and
deterministic shape sampling; user meshes with landmark files. Never touches the internet."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import trimesh

from facesynth import model
from facesynth.digest import file_sha256
from facesynth.errors import ConfigError
from synthetic import synthetic_face

UNREACHABLE = "http://127.0.0.1:9/eos/share/"  # discard port: connection refused at once


@pytest.fixture
def mirror_copy(sfm_env, tmp_path, monkeypatch):
    """A private mirror folder with the two files the project needs."""
    m = tmp_path / "mirror"
    m.mkdir()
    for name in model.SHA256:
        shutil.copy(sfm_env / name, m / name)
    monkeypatch.setenv("FACESYNTH_MIRROR", str(m))
    return m


def test_mirror_folder_fills_cache(mirror_copy):
    p = model.fetch(model.MODEL_FILE)
    assert p.parent == model.cache_dir() / "sfm"
    assert file_sha256(p) == model.SHA256[model.MODEL_FILE]


def test_file_url_mirror(mirror_copy, monkeypatch):
    monkeypatch.setenv("FACESYNTH_MIRROR", mirror_copy.as_uri())
    assert file_sha256(model.fetch(model.MAPPING_FILE)) == model.SHA256[model.MAPPING_FILE]


def test_checksum_mismatch_is_refused(mirror_copy):
    (mirror_copy / model.MODEL_FILE).write_bytes(b"not the surrey face model")
    with pytest.raises(model.ChecksumMismatch, match="sha256") as e:
        model.fetch(model.MODEL_FILE)
    assert "refusing" in str(e.value) and "FACESYNTH_MIRROR" in str(e.value)
    cached = model.cache_dir() / "sfm"
    assert not (cached / model.MODEL_FILE).exists()
    assert not [p for p in cached.iterdir() if p.name.startswith(".tmp-")]  # no partial file left


def test_corrupt_cache_is_replaced(mirror_copy):
    dest = model.cache_dir() / "sfm" / model.MODEL_FILE
    dest.parent.mkdir(parents=True)
    dest.write_bytes(b"truncated download")
    assert file_sha256(model.fetch(model.MODEL_FILE)) == model.SHA256[model.MODEL_FILE]


def test_no_network_message_names_mirror(tmp_path, monkeypatch):
    monkeypatch.setenv("FACESYNTH_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("FACESYNTH_MIRROR", raising=False)
    monkeypatch.setattr(model, "UPSTREAM_URL", UNREACHABLE)
    with pytest.raises(model.ModelUnavailable) as e:
        model.load_sfm()
    msg = str(e.value)
    assert "FACESYNTH_MIRROR" in msg and model.MODEL_FILE in msg and "cannot download" in msg


def test_unreachable_url_mirror_and_empty_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("FACESYNTH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FACESYNTH_MIRROR", UNREACHABLE)
    with pytest.raises(model.ModelUnavailable, match="FACESYNTH_MIRROR"):
        model.fetch(model.MODEL_FILE)
    (tmp_path / "empty").mkdir()
    monkeypatch.setenv("FACESYNTH_MIRROR", str(tmp_path / "empty"))
    with pytest.raises(model.ModelUnavailable, match="mirror folder"):
        model.fetch(model.MODEL_FILE)


def test_sfm_loads_with_landmarks(sfm_env):
    m = model.load_sfm()
    assert m.mean.shape == (3448, 3) and m.faces.shape == (6736, 3) and len(m.eigenvalues) == 63
    assert np.allclose(m.mean.min(0), [-74.5, -82.6, -103.6], atol=0.1)
    assert np.allclose(m.eigenvalues[:2], [56502, 29755], rtol=1e-3)
    lv = m.landmark_vertices
    assert (lv[:8] == -1).all() and (lv[9:17] == -1).all()  # jaw contour: no fixed vertex
    assert lv[8] == 33 and lv[30] == 114  # chin, nose tip (0-based iBUG 8 and 30)
    assert lv[60] == -1 and lv[64] == -1  # inner mouth corners are not defined either
    assert (lv >= 0).sum() == 50
    L = model.sfm_shapes(1)[0].landmarks3d
    assert np.isnan(L[:8]).all() and np.isfinite(L[17:60]).all()
    assert L[36, 0] < 0 < L[45, 0]  # the subject's right eye is at -x


def test_shape_sampling_is_deterministic(sfm_env):
    a = model.sfm_shapes(4, spread=1.0, components=10)
    b = model.sfm_shapes(4, spread=1.0, components=10)
    assert np.array_equal(a[0].vertices, model.load_sfm().mean)
    for x, y in zip(a, b):
        assert np.array_equal(x.vertices, y.vertices)
    # the samples differ from each other and from the mean by millimetres, not metres
    d = [np.abs(s.vertices - a[0].vertices).max() for s in a[1:]]
    assert all(1.0 < x < 60.0 for x in d)
    flat = model.sfm_shapes(3, spread=0.0)
    assert all(np.array_equal(s.vertices, flat[0].vertices) for s in flat)
    wide = model.sfm_shapes(2, spread=2.0, components=10)
    assert np.allclose(wide[1].vertices - a[0].vertices, 2.0 * (a[1].vertices - a[0].vertices))


def test_landmark_index_files(tmp_path):
    idx = np.arange(68) * 3
    idx[:8] = -1
    p = tmp_path / "lm.txt"
    p.write_text("# iBUG order\n" + "\n".join("nan" if v < 0 else str(v) for v in idx))
    assert np.array_equal(model.read_landmark_indices(p, 1000), idx)
    t = tmp_path / "lm.toml"
    t.write_text("[landmark_mappings]\n" + "\n".join(f"{k + 1} = {v}" for k, v in enumerate(idx) if v >= 0))
    assert np.array_equal(model.read_landmark_indices(t, 1000), idx)
    p.write_text("1 2 3")
    with pytest.raises(ConfigError, match="expected 68"):
        model.read_landmark_indices(p, 1000)
    p.write_text(" ".join(["5000"] * 68))
    with pytest.raises(ConfigError, match="outside the mesh"):
        model.read_landmark_indices(p, 1000)


def test_user_mesh_shape(tmp_path):
    face = synthetic_face()
    mesh_path = tmp_path / "face.ply"
    trimesh.Trimesh(face.vertices, face.faces, process=False).export(mesh_path)
    lm_path = tmp_path / "face_landmarks.txt"
    lm_path.write_text("\n".join(str(v) for v in face.landmark_vertices))
    s = model.load_mesh_shape(mesh_path, lm_path, index=0)
    assert np.allclose(s.vertices, face.vertices) and np.array_equal(s.faces, face.faces)
    assert np.array_equal(s.landmark_vertices, face.landmark_vertices)
    assert len(s.source) == 64
    with pytest.raises(ConfigError, match="no such file"):
        model.load_mesh_shape(tmp_path / "missing.obj", lm_path)
