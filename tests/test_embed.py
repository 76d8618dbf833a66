"""Embedders: the ONNX backend on a tiny hand-built model (known outputs), dlib-resnet on real faces."""

from __future__ import annotations

import numpy as np
import pytest
from tiny_onnx import write_tiny_model

from facesynth.config import defaults
from facesynth.embed import EMBED_SCHEMA, FaceFinder, OnnxEmbedder, center_box, check_embed_config, make_embedder
from facesynth.errors import ConfigError
from facesynth.imageio import read_image

W = np.array([[1.0, 0.0, 2.0, 0.5], [0.0, 1.0, -1.0, 0.5], [0.0, 0.0, 3.0, 0.5]], np.float32)


def _cfg(**kw) -> dict:
    cfg = defaults(EMBED_SCHEMA)["embed"]
    cfg.update(kw)
    return cfg


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.onnx"
    write_tiny_model(p, W)
    return p


def _uniform(bgr, size=(40, 30)):
    img = np.zeros((size[1], size[0], 3), np.uint8)
    img[:] = bgr
    return img


def test_onnx_known_outputs_channel_order_mean_std(tiny):
    bgr = (10, 100, 200)
    e = make_embedder(_cfg(embedder="onnx", onnx_model=str(tiny), onnx_input_size=[8, 8], onnx_align="none",
                           onnx_mean=[100.0, 50.0, 0.0], onnx_std=[2.0, 10.0, 5.0]))
    assert isinstance(e, OnnxEmbedder) and e.dim == 4
    X, how = e.embed([_uniform(bgr)], face="center")
    rgb = np.array([200.0, 100.0, 10.0])
    feat = (rgb - [100, 50, 0]) / [2, 10, 5]          # (50, 5, 2)
    np.testing.assert_allclose(X[0], feat @ W, rtol=1e-5)
    assert how == ["center"]
    # BGR order feeds the channels the other way round
    e2 = make_embedder(_cfg(embedder="onnx", onnx_model=str(tiny), onnx_input_size=[8, 8], onnx_align="none",
                            onnx_channels="bgr", onnx_mean=[0.0] * 3, onnx_std=[1.0] * 3))
    np.testing.assert_allclose(e2.embed([_uniform(bgr)])[0][0], np.array(bgr, float) @ W, rtol=1e-5)
    # an inner tensor as the output: the 3-D pooled colour
    e3 = make_embedder(_cfg(embedder="onnx", onnx_model=str(tiny), onnx_input_size=[8, 8], onnx_align="none",
                            onnx_output="feat", onnx_mean=[0.0] * 3, onnx_std=[1.0] * 3))
    assert e3.dim == 3
    np.testing.assert_allclose(e3.embed([_uniform(bgr)])[0][0], rgb, rtol=1e-5)


def test_onnx_batch_equals_single_and_box_crop(tiny):
    e = make_embedder(_cfg(embedder="onnx", onnx_model=str(tiny), onnx_input_size=[8, 8], onnx_align="box",
                           onnx_mean=[0.0] * 3, onnx_std=[255.0] * 3))
    img = np.zeros((60, 60, 3), np.uint8)
    img[20:40, 20:40] = (0, 0, 255)  # a red square: the box crop sees only red
    X, how = e.embed([img, img], boxes=[(20, 20, 20, 20), None], face="auto")
    assert how == ["box", "center"]
    np.testing.assert_allclose(X[0], np.array([1.0, 0.0, 0.0]) @ W, atol=1e-5)
    single = e.embed([img], boxes=[(20, 20, 20, 20)])[0]
    np.testing.assert_allclose(single[0], X[0], atol=1e-6)


def test_onnx_bad_settings_are_config_errors(tiny, tmp_path):
    with pytest.raises(ConfigError, match="onnx_model is required"):
        check_embed_config(_cfg(embedder="onnx"))
    with pytest.raises(ConfigError, match="no such file"):
        check_embed_config(_cfg(embedder="onnx", onnx_model=str(tmp_path / "nope.onnx")))
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ConfigError, match="cannot load"):
        check_embed_config(_cfg(embedder="onnx", onnx_model=str(junk)))
    with pytest.raises(ConfigError, match="onnx_output"):
        check_embed_config(_cfg(embedder="onnx", onnx_model=str(tiny), onnx_input_size=[8, 8],
                                onnx_output="no_such_tensor"))


def test_face_finder_modes():
    f = FaceFinder(center_box=0.5)
    blank = np.full((100, 200, 3), 128, np.uint8)
    assert f.find(blank, None, "auto") == ((75.0, 25.0, 50.0, 50.0), "center")
    assert f.find(blank, (1, 2, 3, 4), "auto") == ((1.0, 2.0, 3.0, 4.0), "box")
    assert f.find(blank, (1, 2, 3, 4), "center")[1] == "center"
    assert f.find(blank, None, "box")[1] == "center"
    assert center_box((250, 250, 3), 0.4) == (75.0, 75.0, 100.0, 100.0)


def test_dlib_resnet_on_real_faces(lfw_dir):
    e = make_embedder(_cfg())
    a1 = read_image(lfw_dir / "images" / "Abdullah_Gul" / "Abdullah_Gul_0013.jpg")
    a2 = read_image(lfw_dir / "images" / "Abdullah_Gul" / "Abdullah_Gul_0014.jpg")
    other = read_image(lfw_dir / "images" / "Zach_Safrin" / "Zach_Safrin_0001.jpg")
    X, how = e.embed([a1, a2, other, a1[:, ::-1].copy()])
    assert X.shape == (4, 128) and how == ["hog"] * 4
    d = lambda i, j: float(np.linalg.norm(X[i] - X[j]))
    assert d(0, 1) < 0.6 < d(0, 2)  # dlib's own decision distance
    assert d(0, 3) < 0.4            # a mirrored image is nearly the same face
    again, _ = e.embed([a1])
    np.testing.assert_allclose(again[0], X[0], atol=1e-6)  # deterministic
    chips = e.chips([a1[:, :, ::-1].copy()], [e.finder.find(a1[:, :, ::-1].copy(), None, "auto")[0]])
    assert chips[0].shape == (150, 150, 3)
    assert e.versions()["model_sha256"] and len(e.versions()["model_sha256"]) == 64


def test_flip_averages_the_mirror_image(tmp_path):
    flat = tmp_path / "flat.onnx"  # no pooling: the features see where colours are
    write_tiny_model(flat, np.random.default_rng(0).normal(size=(3 * 4 * 4, 5)), size=(4, 4), gap=False)
    base = dict(embedder="onnx", onnx_model=str(flat), onnx_input_size=[4, 4], onnx_align="box",
                onnx_mean=[0.0] * 3, onnx_std=[1.0] * 3)
    img = np.zeros((40, 60, 3), np.uint8)
    img[:, :20] = (255, 0, 0)    # blue left third
    img[:, 20:] = (0, 0, 200)    # red elsewhere
    box = (10, 5, 20, 20)        # half blue, half red
    plain = make_embedder(_cfg(**base, flip=False))
    flip = make_embedder(_cfg(**base, flip=True))
    a = plain.embed([img], [box])[0][0]
    m = plain.embed([np.ascontiguousarray(img[:, ::-1])], [(60 - 10 - 20, 5, 20, 20)])[0][0]
    np.testing.assert_allclose(flip.embed([img], [box])[0][0], (a + m) / 2, atol=1e-4)
    assert not np.allclose(a, m)  # the mirror crop sees other colours


def test_embedder_takes_unset_keys_from_the_schema():
    """One source for each default: an embedder built from a partial section behaves as the schema says."""
    from facesynth.embed import EmbedSettings

    e = make_embedder({})
    s = EmbedSettings()
    assert e.flip is s.flip is True
    assert (e.finder.upsample, e.finder.select, e.finder.center_box) == (s.upsample, s.select, s.center_box)
    assert (e.padding, e.jitters) == (s.chip_padding, s.jitters)
    with pytest.raises(ConfigError, match="unknown key embed.flipp"):
        make_embedder({"flipp": False})


def _chip_rect(rgb, points5):
    import dlib

    from facesynth.embed.align import dlib_rect

    pts = dlib.points([dlib.point(int(round(x)), int(round(y))) for x, y in points5])
    d = dlib.get_face_chip_details(dlib.full_object_detection(dlib_rect((0, 0, 1, 1)), pts), 150, 0.25)
    r = d.rect
    return np.array([r.left(), r.top(), r.right(), r.bottom()]), d.angle


def test_landmark_alignment_equals_the_detector_chip(lfw_dir):
    """A photo aligned from the landmarks stage's 68 points (dlib's 5 of them) gets the chip dlib's
    own 5-point predictor makes in the same HOG box: the same chip box within 2 px (median over
    the photos; the two predictors differ by ~1.5 px a point), and features that agree; `embed`
    says it aligned from landmarks and searched for nothing."""
    import cv2

    from facesynth.embed.align import five_points
    from facesynth.landmarks import FaceLandmarker

    e = make_embedder(_cfg(flip=False))
    lmk = FaceLandmarker.from_config({})
    paths = sorted((lfw_dir / "images").glob("*/*.jpg"))[::97][:30]
    rect_diff, feats_old, feats_new = [], [], []
    for p in paths:
        bgr = read_image(p)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        box, how = e.finder.find(rgb, None, "detect")
        face = lmk.find(rgb)[0]
        if how != "hog" or face.detector != "dlib-hog":
            continue
        old_rect, old_angle = _chip_rect(rgb, e.aligner.points(rgb, box))
        new_rect, new_angle = _chip_rect(rgb, five_points(face.points))
        rect_diff.append(np.abs(old_rect - new_rect).max())
        x_old, h_old = e.embed([bgr], face="detect")
        x_new, h_new = e.embed([bgr], points=[face.points])
        assert h_old == ["hog"] and h_new == ["landmarks"]
        feats_old.append(x_old[0])
        feats_new.append(x_new[0])
    assert len(rect_diff) >= 20
    assert np.median(rect_diff) <= 2.0, rect_diff
    a, b = np.array(feats_old), np.array(feats_new)
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert np.median(cos) > 0.99, cos


def test_a_turned_views_chip_keeps_the_face_by_its_68_points(sfm_env):
    """The landmarks a 75-degree view records (the SFM mean's, projected by the view's camera)
    put the far eye's corners beside the nose: dlib's 5 of them set the eyes close together and
    the chip zooms onto the near cheek (its box about half the frontal view's); the 68-point chip
    (`align.chip_points` layout 68: the 51 points from the brows down, the inner mouth corners the
    tables do not place taken at the outer ones) keeps about three quarters of it, a profile being
    narrower. A frontal view's two chips agree; points missing above the jaw fall back to the 5."""
    from facesynth.bake.views import target_camera
    from facesynth.embed.align import chip_points, five_points
    from facesynth.model import sfm_shapes

    L3 = sfm_shapes(1)[0].landmarks3d.astype(np.float64)
    assert not np.isfinite(L3[[60, 64]]).any()  # the inner mouth corners: no vertex of their own

    def projected(yaw):
        K, R, t = target_camera(yaw, 0.0, 0.0)
        q = (L3 @ R.T + t) @ K.T
        return q[:, :2] / q[:, 2:3]

    def side(points):  # the chip box's width in the view (px)
        left, _, right, _ = _chip_rect(None, points)[0]
        return right - left + 1

    front, turned = projected(0.0), projected(75.0)
    p68 = chip_points(front, 68)
    assert p68.shape == (68, 2) and np.isfinite(p68).all()
    np.testing.assert_array_equal(p68[60], front[48])
    np.testing.assert_array_equal(chip_points(front, 5), five_points(front))
    s5, s68 = side(chip_points(front, 5)), side(p68)
    assert abs(s5 - s68) < 0.15 * s68
    t5, t68 = side(chip_points(turned, 5)), side(chip_points(turned, 68))
    assert t5 < 0.55 * s5  # the 5 points zoom in about twice
    assert t68 > 0.65 * s68 and t68 > 1.4 * t5  # the 68 keep most of the face (a profile is narrower)
    gap = turned.copy()
    gap[19] = np.nan  # a brow point missing: the 5 points
    assert chip_points(gap, 68).shape == (5, 2)
    with pytest.raises(ValueError, match="chip layout"):
        chip_points(front, 12)
