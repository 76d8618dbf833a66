"""The person's own jaw line in the revealed cheek of turned views (``render.beyond_jaw``, issue 13):
a photo whose face is narrower than the generic one shows, in a turned view, the wall beside its
jaw inside the cheek. With ``skin`` that wall takes the jaw's skin in the neck's shade; nothing
else in the photo or in the view changes."""

from __future__ import annotations

import numpy as np
import pytest

from facesynth import bake, ibug, render
from facesynth.render.beyond_jaw import INSET, REACH, jaw_skin_photo
from facesynth.tables import REGION_FACE

SKIN, WALL = np.array([60.0, 110.0, 200.0]), np.array([235.0, 225.0, 215.0])


def _flat_photo(size: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """A skin-coloured face (the polygon of its jaw and brows) on a light wall, and its landmarks."""
    import cv2

    lm = (ibug.REFERENCE_LAYOUT.astype(np.float64) * size) - 0.5
    img = np.empty((size, size, 3), np.uint8)
    img[:] = WALL
    outline = np.concatenate([lm[ibug.JAW], lm[ibug.BROWS][::-1]])
    cv2.fillPoly(img, [np.round(outline * 8).astype(np.int32)], SKIN.tolist(), cv2.LINE_8, 3)
    return img, lm


def _as_shaded_skin(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For BGR colours (..., 3): the gain g that makes g x SKIN closest to each, and how far (max
    over channels) each is from g x SKIN."""
    c = np.asarray(bgr, np.float64)
    g = (c @ SKIN) / (SKIN @ SKIN)
    return g, np.abs(c - g[..., None] * SKIN).max(-1)


def _outwards(lm: np.ndarray, i: int, px: float) -> np.ndarray:
    """The pixel `px` beyond jaw point `i`, away from the face's centre."""
    c = lm[ibug.NOSE_TIP]
    u = (lm[i] - c) / np.linalg.norm(lm[i] - c)
    return np.round(lm[i] + u * px).astype(int)


def test_the_wall_beyond_one_side_of_the_jaw_takes_the_jaws_skin_in_its_shade():
    photo, lm = _flat_photo()
    out = jaw_skin_photo(photo, lm, left=True)
    assert out is not None and out.shape == photo.shape and out.dtype == np.uint8
    width = np.linalg.norm(lm[16] - lm[0])
    changed = np.abs(out.astype(int) - photo).max(2) > 0
    for i in (4, 5, 6, 7):  # beside the lower jaw, on the left: skin's hue, darker than the skin
        for px in (6, 9, 12):
            x, y = _outwards(lm, i, px)
            gain, off_skin = _as_shaded_skin(out[y, x])
            assert 0.55 < gain < 0.95 and off_skin < 20, (i, px, out[y, x])  # the skin, shaded: not the wall
    # the shade is darkest at the line and lighter farther out
    near, far = (out[tuple(_outwards(lm, 6, px)[::-1])].astype(float).sum() for px in (4, 16))
    assert near < far
    # unchanged: the face itself, the other side, beside the ear, and beyond the reach
    import cv2

    inside = (np.abs(photo.astype(int) - SKIN).max(2) < 1).astype(np.uint8)
    deep = cv2.distanceTransform(inside, cv2.DIST_L2, 3) > INSET * width + 2  # inside the drawn-in line
    assert not changed[deep > 0].any()
    assert changed[(inside > 0) & ~deep].any()  # the cheek's outermost pixels, just inside the landmarks
    for i in (9, 11, 13):
        x, y = _outwards(lm, i, 6)
        assert not changed[y, x]
    x, y = _outwards(lm, 0, 4)
    assert not changed[y, x]
    x, y = _outwards(lm, 6, REACH * width + 4)
    assert not changed[y, x]
    # the mirror image's right side is this one's left
    mirrored = jaw_skin_photo(np.ascontiguousarray(photo[:, ::-1]),
                              np.stack([photo.shape[1] - 1 - lm[:, 0], lm[:, 1]], 1)[ibug.FLIP_PERMUTATION], left=False)
    back = mirrored[:, ::-1].astype(int)
    also = np.abs(back - photo).max(2) > 0
    assert (changed & also).sum() > 0.9 * (changed | also).sum()  # the same pixels, but for the raster's ties
    assert np.median(np.abs(back - out).max(2)[changed | also]) <= 6  # the grid falls a little differently


def test_no_repaint_without_a_jaw_to_paint_beyond():
    photo, lm = _flat_photo()
    bad = lm.copy()
    bad[3] = np.nan
    assert jaw_skin_photo(photo, bad, left=True) is None
    assert jaw_skin_photo(photo, lm * 0.01, left=True) is None  # a face of a pixel or two
    far = lm + 5000.0  # a jaw outside the photo
    assert jaw_skin_photo(photo, far, left=True) is None


def _narrow_face(narrower: float = 0.15, yaws: tuple = (0, 40)):
    """The synthetic head baked at `yaws`, and a near-frontal photo of it whose face is painted
    narrower than the generic one: skin inside a jaw line drawn within the face's outline by
    `narrower` of its radius towards the nose (a person with a narrower jaw), the wall beyond it."""
    import cv2

    from facesynth.bake.views import pixel_rays
    from synthetic import synthetic_face
    from test_context import PHOTO, synthetic_photo

    scene = bake.scene_from_shape(synthetic_face(), ears=False, head_side=1.0, head_side_from=35.0,
                                  head_side_texture="temple")[0]
    tables = [bake.bake_view(scene, yaw) for yaw in yaws]
    _, lm = synthetic_photo(scene, (5, 0, 0))
    K, R, t = bake.target_camera(5, 0, 0, PHOTO)
    C, d = pixel_rays(K, R, t, PHOTO.size)
    tri, _ = bake.first_hits(scene.for_yaw(0.0), C, d)
    h, w = PHOTO.size
    face = (scene.for_yaw(0.0).tri_region[tri] == REGION_FACE).reshape(h, w)
    # the synthetic face has no jaw vertices: its jaw points are laid on its outline, from beside
    # the eyes round the chin, and drawn in towards the nose (the person's narrower jaw)
    centre = lm[ibug.NOSE_TIP]
    ys, xs = np.nonzero(face)
    angle = np.arctan2(ys - centre[1], xs - centre[0])
    radius = np.hypot(ys - centre[1], xs - centre[0])
    jaw = []
    for a in np.linspace(np.pi, 0.0, 17):  # image left (point 0), down through the chin, to the right
        sel = np.abs(np.angle(np.exp(1j * (angle - a)))) < 0.05
        r_max = radius[sel].max()
        jaw.append(centre + (1.0 - narrower) * r_max * np.array([np.cos(a), np.sin(a)]))
    lm = lm.copy()
    lm[ibug.JAW] = np.array(jaw)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = WALL
    cv2.fillPoly(img, [np.round(np.concatenate([lm[ibug.JAW], lm[ibug.BROWS][::-1]]) * 8).astype(np.int32)],
                 SKIN.tolist(), cv2.LINE_8, 3)
    return tables, img, lm


@pytest.fixture(scope="module")
def narrow_face():
    """`_narrow_face`: 15 % narrower, views at 0 and 40 degrees."""
    return _narrow_face()


def _views(tables, img, lm, mode: str, targets=(0, 40), **kw) -> dict:
    r = render.Renderer(tables, render.RenderSettings(targets=list(targets), aligned=False, symmetry=False,
                                                       beyond_jaw=mode, **kw))
    out = r.render(img, lm, "narrow")
    assert not out.flipped
    return {v.pose[0]: v.image.astype(np.float64) for v in out.views}, r


def test_a_turned_view_of_a_narrower_face_shows_skin_not_wall_inside_the_cheek(narrow_face):
    tables, img, lm = narrow_face
    skin, r = _views(tables, img, lm, "skin")
    photo, _ = _views(tables, img, lm, "photo")
    assert np.array_equal(skin[0.0], photo[0.0])  # the frontal view keeps the person's outline
    cheek = r.tables[(40.0, 0.0, 0.0)][tables[1].shape_index].beyond_jaw
    assert cheek is not None and cheek.left and len(cheek.idx) > 200
    on = np.zeros(224 * 224, bool)
    on[cheek.idx] = True
    assert (np.asarray(tables[1].region).reshape(-1)[cheek.idx] == REGION_FACE).all()
    before, after = photo[40.0].reshape(-1, 3), skin[40.0].reshape(-1, 3)
    behind = np.zeros(224 * 224, bool)  # the skin behind the jaw (render.jaw_side) samples the same copy,
    js = r.tables[(40.0, 0.0, 0.0)][tables[1].shape_index].jaw_side
    behind[js.skin_idx] = True
    under = np.zeros(224 * 224, bool)  # and the neck below it fades from that skin
    if js.under is not None:
        under[js.under.idx] = True
    assert np.array_equal(before[~on & ~behind & ~under], after[~on & ~behind & ~under])  # only the cheek, behind it
    wall = np.abs(before - WALL).max(1) < 25  # the wedge of wall inside the cheek
    changed = on & (np.abs(after - before).max(1) > 30)
    assert (changed & wall).sum() > 50  # the wall repainted ...
    gain, off_skin = _as_shaded_skin(after[changed])
    assert 0.55 < np.median(gain) < 0.95 and np.median(off_skin) < 20  # ... with the skin, shaded
    # the skin laid behind the jaw was the wall beside the narrower jaw, and is the jaw's skin now
    walled = behind & (np.abs(before - WALL).max(1) < 40)
    assert walled.sum() > 50 and np.median(np.abs(after[walled] - WALL).max(1)) > 60
    # the skin already there stays
    face_skin = on & (np.abs(before - SKIN).max(1) < 3)
    assert face_skin.sum() > 100 and np.median(np.abs(after[face_skin] - before[face_skin]).max(1)) == 0


def test_the_opencv_sampler_repaints_the_same_cheek(narrow_face):
    tables, img, lm = narrow_face
    fused, _ = _views(tables, img, lm, "skin")
    cv, _ = _views(tables, img, lm, "skin", kernel="opencv")
    assert np.abs(fused[40.0] - cv[40.0]).max() <= 2


def test_a_much_narrower_face_leaves_no_wall_in_the_cheek_of_a_profile_view():
    """A face 30 % narrower than the generic one seen at 75 degrees: the face pixels whose photo
    sample lies in the repainted wall beyond its jaw reach far into the view's cheek (the light
    fleck at mouth height of the demo's 55-75 degree views, before `EDGE_BAND` covered them);
    with ``skin`` every one of them shows the jaw's skin, none the wall."""
    tables, img, lm = _narrow_face(0.3, (0, 75))
    skin, r = _views(tables, img, lm, "skin", targets=(0, 75))
    photo, _ = _views(tables, img, lm, "photo", targets=(0, 75))
    t = r.tables[(75.0, 0.0, 0.0)][tables[1].shape_index]
    face = np.flatnonzero(np.asarray(t.region).reshape(-1) == REGION_FACE)
    cam = r.fitter.fit(lm, r.shapes[tables[1].shape_index], r.intrinsics(img.shape[1], img.shape[0]))
    U = np.asarray(tables[1].U, np.float64).reshape(-1, 3)[face]
    q = np.c_[U, np.ones(len(U))] @ cam.P.T
    x, y = np.round(q[:, :2] / q[:, 2:]).astype(int).T
    repainted = np.abs(jaw_skin_photo(img, lm, left=True).astype(int) - img).max(2) > 30
    inside = (x >= 0) & (x < img.shape[1]) & (y >= 0) & (y < img.shape[0])
    hit = face[inside][repainted[y[inside], x[inside]]]  # view pixels sampling the repainted wall
    assert len(hit) > 300
    wall_before = np.abs(photo[75.0].reshape(-1, 3)[hit] - WALL).max(1) < 25
    wall_after = np.abs(skin[75.0].reshape(-1, 3)[hit] - WALL).max(1) < 25
    assert wall_before.mean() > 0.8 and wall_after.mean() < 0.02
