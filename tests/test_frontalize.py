"""Frontalized views of turned photos (render.frontalize): the far half, far eye included, is the
near half mirrored, checked on a synthetic head whose texture is left-right symmetric (so the
true frontal view is known); frontalize_max_yaw; render.unseen_views face."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from facesynth import render
from facesynth.bake import ViewSpec, bake_view
from facesynth.render import camera
from facesynth.render.frontalize import far_half_weights, prepare_frontalizer
from facesynth.render.input_pose import InputPose
from facesynth.render.renderer import load_tables
from facesynth.landmarks import pose as P
from facesynth.tables import REGION_FACE, REGION_HEAD

from test_render import tables_dir, scene, texture  # noqa: F401  (fixtures)


def symmetric_photo(scene, yaw: float, size: int = 240):
    """A synthetic photo at `yaw` whose texture is the same at x and -x (uint8 BGR), and its 68
    landmarks (the outer mouth corners stand in for the inner ones, as in test_render.photo)."""
    t = bake_view(scene, yaw, 0.0, 0.0, ViewSpec(size=(size, size), focal=camera.DEFAULT_FOCAL * size,
                                                distance=1000.0))
    L3 = np.array(scene.landmarks3d, np.float64)
    L3[60], L3[64] = L3[48], L3[54]
    lm = camera.Camera(K=t.K, R=t.R, t=t.t).project(np.nan_to_num(L3)).astype(np.float32)
    return texture(np.abs(t.U) * [1, 0, 0] + t.U * [0, 1, 1]), lm


def frontal_view(renderer, img, lm, yaw):
    out = renderer.render(img, lm, "k", InputPose(yaw, 0.0, 0.0, 0.9, P.visible_landmarks(yaw)))
    (v,) = [v for v in out.views if v.pose == (0.0, 0.0, 0.0)]
    return v


@pytest.mark.parametrize("yaw", [50.0, 70.0])
def test_frontalized_view_is_the_near_half_mirrored(scene, tables_dir, yaw):  # noqa: F811
    """A turned photo of a symmetric head: the frontalized view matches the true frontal view on
    the far half of the face (far eye included) much better than soft symmetry does, whose far
    half keeps part of what the photo shows there (background, the wrong side), and never mirrors
    the eye."""
    img, lm = symmetric_photo(scene, yaw)
    tables = {(t.shape_index, round(t.yaw)): t for t in load_tables(tables_dir)}
    front = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, frontalize=True,
                                                                           frontalize_max_yaw=91.0))
    v = frontal_view(front, img, lm, yaw)
    table = tables[(v.shape, 0)]
    U = np.asarray(table.U)
    truth = texture(np.abs(U) * [1, 0, 0] + U * [0, 1, 1])
    face = np.asarray(table.region) == REGION_FACE
    far = face & (np.nan_to_num(U[..., 0]) * np.sign(v.camera.center[0]) < -10.0)  # 10 mm past the midline
    near = face & (np.nan_to_num(U[..., 0]) * np.sign(v.camera.center[0]) > 10.0)
    far_eye = far & np.asarray(table.eye_mask, bool)
    assert far_eye.sum() > 50

    def err(view, m):
        return float(np.abs(view.astype(float) - truth.astype(float))[m].mean())

    # the old behaviour, soft symmetry on the frontal view: frontalize's frontal view of an input
    # below frontalize_min_yaw
    soft = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, frontalize=True,
                                                                          frontalize_min_yaw=90.0,
                                                                          frontalize_max_yaw=91.0,
                                                                          targets=[0.0]))
    s = frontal_view(soft, img, lm, yaw)
    assert err(v.image, far) < 3.0 and err(v.image, far) < 0.5 * err(s.image, far)
    assert err(v.image, far_eye) < 3.0 and err(v.image, far_eye) < 0.5 * err(s.image, far_eye)
    assert err(v.image, near) == pytest.approx(err(s.image, near), abs=1.0)  # the near half is the photo's


def test_far_half_weights(tables_dir):  # noqa: F811
    """0 on the camera's half, 1 beyond the band on the other, none for a camera on the midline;
    the eye regions take their mirror's colour like any other pixel."""
    (table,) = [t for t in load_tables(tables_dir) if t.shape_index == 0 and t.yaw == 0.0]
    sym = prepare_frontalizer(table)
    x = sym.P[:, 0]
    w = far_half_weights(sym, np.array([500.0, 0.0, 800.0]), band=8.0)
    assert np.all(w[x > 0] == 0) and np.all(w[x < -8.0] == sym.keep[x < -8.0])
    assert w.max() == pytest.approx(1.0) and 0 < w[(x < -1) & (x > -7)].mean() < 1
    mirrored = far_half_weights(sym, np.array([-500.0, 0.0, 800.0]), band=8.0)
    assert np.all(mirrored[x < 0] == 0) and np.all(mirrored[x > 8.0] == sym.keep[x > 8.0])
    assert not far_half_weights(sym, np.array([0.0, 0.0, 800.0])).any()
    assert (sym.keep_map[np.asarray(table.eye_mask, bool)] > 0).any()  # the eyes may be mirrored


def test_frontalize_leaves_frontal_inputs_and_other_views_alone(scene, tables_dir):  # noqa: F811
    """Below frontalize_min_yaw no frontal view is added and no view changes; a frontal input's
    frontal view keeps soft symmetry (its eyes untouched)."""
    from test_render import photo

    img, lm = photo(scene, 30.0)
    pose = InputPose(30.0, 0.0, 0.0, 0.9, P.visible_landmarks(30.0))
    plain = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False))
    front = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, frontalize=True))
    a, b = plain.render(img, lm, "k", pose), front.render(img, lm, "k", pose)
    assert [v.view for v in a.views] == [v.view for v in b.views]
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a.views, b.views))
    img, lm = photo(scene, 5.0)
    pose = InputPose(5.0, 0.0, 0.0, 0.9, P.visible_landmarks(5.0))
    a, b = plain.render(img, lm, "k", pose), front.render(img, lm, "k", pose)
    fa, fb = ([v.image for v in o.views if v.pose == (0.0, 0.0, 0.0)][0] for o in (a, b))
    assert np.array_equal(fa, fb)


def test_frontalize_max_yaw(scene, tables_dir):  # noqa: F811
    """Inputs turned frontalize_max_yaw or more get no frontal view (the photo sees the middle of
    the face edge-on); below it they do."""
    from test_render import photo

    def poses(settings, yaw):
        img, lm = photo(scene, yaw)
        r = render.Renderer.from_folder(tables_dir, settings)
        return sorted({v.pose[0] for v in r.render(img, lm, "k", InputPose(yaw, 0.0, 0.0, 0.9,
                                                                         P.visible_landmarks(yaw))).views})

    on = render.RenderSettings(aligned=False, frontalize=True)
    assert on.frontalize_max_yaw == 60.0
    assert poses(on, 50.0) == [0.0, 55.0, 75.0]
    assert 0.0 not in poses(on, 70.0)
    assert 0.0 in poses(render.RenderSettings(aligned=False, frontalize=True, frontalize_max_yaw=91.0), 70.0)


def test_unseen_views_face_renders_the_face_alone(scene, tables_dir):  # noqa: F811
    """A full profile's 55-degree view, over max_unseen, is written with unseen_views face (default):
    the face region only, every other pixel the background colour, reported in face_only (and
    not in skipped); the 75-degree view keeps the head and background."""
    from test_render import photo

    img, lm = photo(scene, 85.0)
    profile = InputPose(85.0, 0.0, 0.0, 0.9, P.visible_landmarks(85.0))
    r = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, background=[7, 8, 9]))
    assert r.settings.unseen_views == "face"  # the default
    out = r.render(img, lm, "k", profile)
    assert sorted({v.pose[0] for v in out.views}) == [55.0, 75.0]
    assert not out.skipped and list(out.face_only) == ["yaw55"] and out.face_only["yaw55"] > 0.1
    tables = {(t.shape_index, round(t.yaw)): t for t in load_tables(tables_dir)}
    for v in out.views:
        not_face = np.asarray(tables[(v.shape, round(v.pose[0]))].region) != REGION_FACE
        at_background = (v.image[not_face] == [7, 8, 9]).all(1).mean()
        assert (at_background == 1.0) if v.pose[0] == 55.0 else (at_background < 0.5)
        assert v.context == ("face" if v.pose[0] == 55.0 else "head+background")  # the index's context column
    skip = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, unseen_views="skip"))
    assert list(skip.render(img, lm, "k", profile).skipped) == ["yaw55"]


def test_unseen_views_summary():
    """The job's summary counts the views over max_unseen from the journal records, each kind
    on its own line; nothing when there are none."""
    from facesynth.render.stage import unseen_views_summary

    records = [{"face_only_views": {"yaw55": 0.14}}, {"face_only_views": {"yaw55": 0.2, "yaw75": 0.12}},
               {"skipped_views": {"yaw55": 0.3}}, {}]
    result = {"text": "3 done"}
    unseen_views_summary(records, result, 0.1)
    assert result["face_only_views"] == 3 and result["skipped_views"] == 1
    assert "3 target views of 2 items rendered as the face alone" in result["text"]
    assert "1 target views of 1 items not written" in result["text"] and "max_unseen 0.1" in result["text"]
    quiet = {"text": "1 done"}
    unseen_views_summary([{}], quiet, 0.1)
    assert quiet == {"text": "1 done"}


def test_fixed_frontal_target_of_a_turned_photo_is_frontalized(scene, tables_dir):  # noqa: F811
    """A fixed targets list's frontal view of a photo turned frontalize_min_yaw or more is
    frontalized without render.frontalize (soft symmetry left its far half smeared with the
    photo's wall and cheek). The mirror stops at the head: the background beyond the context
    mirror's band keeps the photo's own colours (mirrored whole, the view was symmetric to its
    edges: two of every person or logo beside the head). Renderers that can give no turned photo
    a frontal view prepare no frontalizer."""
    yaw = 45.0
    img, lm = symmetric_photo(scene, yaw)
    tables = {(t.shape_index, round(t.yaw)): t for t in load_tables(tables_dir)}
    fixed = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, targets=[0.0, 40.0]))
    assert fixed.settings.frontalize_min_yaw == 35.0 and not fixed.settings.frontalize
    assert fixed.frontalizers and {pose for pose, _ in fixed.frontalizers} == {(0.0, 0.0, 0.0)}  # not 22: no target
    v = frontal_view(fixed, img, lm, yaw)
    soft = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, targets=[0.0, 40.0],
                                                                          frontalize_min_yaw=89.0))
    assert not soft.frontalizers
    s = frontal_view(soft, img, lm, yaw)
    table = tables[(v.shape, 0)]
    U = np.asarray(table.U)
    truth = texture(np.abs(U) * [1, 0, 0] + U * [0, 1, 1])
    region = np.asarray(table.region)
    side = np.sign(v.camera.center[0])
    far = (region == REGION_FACE) & (np.nan_to_num(U[..., 0]) * side < -10.0)

    def err(view, m):
        return float(np.abs(view.astype(float) - truth.astype(float))[m].mean())

    assert err(v.image, far) < 3.0 and err(v.image, far) < 0.5 * err(s.image, far)
    # background far beyond the head's outline on the far side: the photo's own in both
    solid = np.isin(region, (REGION_FACE, REGION_HEAD))
    gap = cv2.distanceTransform((~solid).astype(np.uint8), cv2.DIST_L2, 3) / camera.px_per_mm(table.K, table.R, table.t)
    beyond = (gap > yaw + 30.0) & (np.nan_to_num(U[..., 0]) * side < -60.0) & np.isfinite(U).all(2)
    assert beyond.sum() > 200
    assert np.array_equal(v.image[beyond], s.image[beyond])
    whole = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, targets=[0.0, 40.0],
                                                                           symmetry_context=False))
    w = frontal_view(whole, img, lm, yaw)
    assert np.abs(w.image[beyond].astype(int) - s.image[beyond]).mean() > 5.0  # mirrored whole
    # no frontal target for a turned photo, or mirroring off: nothing prepared
    assert not render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False)).frontalizers
    off = render.RenderSettings(aligned=False, targets=[0.0, 40.0], symmetry=False)
    assert not render.Renderer.from_folder(tables_dir, off).frontalizers
    assert render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, frontalize=True)).frontalizers


def test_slightly_turned_view_of_a_turned_photo_takes_the_rim_mirror(scene, tables_dir):  # noqa: F811
    """The 22-degree view of a photo turned 45: the far side's face rim and head take their
    mirror (the generic face's far edge lands beyond the person's in such a photo: wall or the
    next person down the cheek), much closer to the true view there; the eyes and the near half
    are exactly what they are without it."""
    yaw = 45.0
    img, lm = symmetric_photo(scene, yaw)
    tables = {(t.shape_index, round(t.yaw)): t for t in load_tables(tables_dir)}
    views = []
    for extra in ({}, {"frontalize_min_yaw": 89.0}):
        r = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, targets=[0.0, 22.0], **extra))
        out = r.render(img, lm, "k", InputPose(yaw, 0.0, 0.0, 0.9, P.visible_landmarks(yaw)))
        (v,) = [v for v in out.views if v.pose == (22.0, 0.0, 0.0)]
        views.append(v)
    v, plain = views
    assert v.shape == plain.shape
    table = tables[(v.shape, 22)]
    U = np.asarray(table.U)
    truth = texture(np.abs(U) * [1, 0, 0] + U * [0, 1, 1])
    region = np.asarray(table.region)
    x = np.nan_to_num(U[..., 0]) * np.sign(v.camera.center[0])
    face = region == REGION_FACE
    rim = face & (x < -10.0) & (cv2.distanceTransform(face.astype(np.uint8), cv2.DIST_L2, 3) < 4)
    head = (region == REGION_HEAD) & (x < -40.0)
    assert rim.sum() > 100 and head.sum() > 100

    def err(view, m):
        return float(np.abs(view.astype(float) - truth.astype(float))[m].mean())

    assert err(v.image, rim) < 8.0 and err(v.image, rim) < 0.3 * err(plain.image, rim)
    assert err(v.image, head) < 0.5 * err(plain.image, head)
    eyes = np.asarray(table.eye_mask, bool)
    assert np.array_equal(v.image[eyes], plain.image[eyes])
    near = face & (x > 5.0)
    assert np.array_equal(v.image[near], plain.image[near])
