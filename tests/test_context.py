"""The context a photo can texture (issue 13): a synthetic scene — a textured back plane behind
the synthetic head — is ray-cast into a "photo" here, then rendered to turned views through the
baked tables, as `facesynth render` does. No background pixel of a view may take the head's
colour (a second copy of the head's edge), and the background it shows is the plane's texture
where the photo sees the plane."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from facesynth import bake, render
from facesynth.bake.views import pixel_rays
from facesynth.render import native
from synthetic import synthetic_scene
from facesynth.tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_SIDE_PLANE

HEAD_BGR = (40.0, 40.0, 220.0)  # the head and face: red; the plane's texture has red 25
PHOTO = bake.ViewSpec(size=(250, 250), focal=750.0, distance=1100.0)  # K^I of a 250 px photo (focal 3 x 250)


def plane_texture(P: np.ndarray) -> np.ndarray:
    """float (..., 3) BGR of the back plane at points P (..., 3): stripes in x and y."""
    x, y = P[..., 0], P[..., 1]
    return np.stack([128 + 90 * np.sin(y / 9.0), 128 + 90 * np.sin(x / 11.0), np.full_like(x, 25.0)], -1)


def synthetic_photo(scene: bake.Scene, pose) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 (250, 250, 3) photo, float (68, 2) landmarks) of the scene's frontal background and
    head seen from `pose` (yaw, pitch, roll)."""
    K, R, t = bake.target_camera(*pose, PHOTO)
    C, d = pixel_rays(K, R, t, PHOTO.size)
    front = scene.for_yaw(0.0)
    tri, dist = bake.first_hits(front, C, d)
    assert (tri >= 0).all()
    P = C + d * dist[:, None]
    plane = front.tri_region[tri] == REGION_BACK_PLANE
    img = np.where(plane[:, None], plane_texture(P), np.array(HEAD_BGR))
    L = np.asarray(scene.landmarks3d, np.float64)
    q = (L @ R.T + t) @ K.T
    xy = q[:, :2] / q[:, 2:3]
    xy[~np.isfinite(xy).all(1)] = np.nanmean(xy, 0)  # points with no 3D vertex: unused by the fit
    return np.clip(img, 0, 255).astype(np.uint8).reshape(250, 250, 3), xy


@pytest.fixture(scope="module")
def scene_tables():
    scene = synthetic_scene(ears=False)
    return scene, [bake.bake_view(scene, yaw) for yaw in (0, 40)]


@pytest.mark.parametrize("pose", [(0, 0, 0), (15, 0, 0), (-15, 0, 0), (0, -10, 0), (8, 8, 0)])
def test_background_of_a_turned_view_is_the_plane_never_the_head(scene_tables, pose):
    scene, tables = scene_tables
    photo, landmarks = synthetic_photo(scene, pose)
    # the view as the table frames it (a mirrored photo's view not mirrored back: render.mirror_back),
    # the photo's tilt levelled all through the scene's own geometry (render.tilt_levelled: 1): by
    # default part of a tilted photo's pitch stays in the texture, the plane's with it
    settings = dict(targets=[40], aligned=False, symmetry=False, mirror_back=False)
    r = render.Renderer(tables, render.RenderSettings(**settings, tilt_levelled=1.0))
    out = r.render(photo, landmarks, "synthetic")
    view, table = out.views[0].image, tables[1]
    default = render.Renderer(tables, render.RenderSettings(**settings)).render(photo, landmarks, "synthetic")
    if pose[0]:
        assert out.flipped == (pose[0] < 0)  # a photo showing the other side is mirrored first
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    assert background.mean() > 0.4
    # beyond the head's outline (2 px of anti-aliasing by the cubic sampling), no background
    # pixel has the head's colour
    outline = cv2.dilate((~background).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    far = background & ~outline
    assert not (view[far][:, 2] > 120).any(), f"{(view[far][:, 2] > 120).sum()} background pixels took the head's red"
    # by default a tilted photo's head lands a few pixels off the table's outline (the pitch left in
    # the texture): a sliver of it at most, 37 pixels of 16,000 at 8 degrees
    sliver = (default.views[0].image[far][:, 2] > 120).mean()
    assert sliver < 0.005 if pose[1] else sliver == 0, sliver
    # where the photo sees the plane, the view shows its texture at the table's 3D point (with
    # render.contour_blur on, beyond the band beside the head that it softens)
    if r.settings.contour_blur is not None:
        far &= cv2.distanceTransform(outline.astype(np.uint8) ^ 1, cv2.DIST_L2, 3) > r.settings.contour_blur
    cam = out.views[0].camera
    U = table.U.astype(np.float64)
    if out.flipped:  # the mirrored photo of the (symmetric) scene: the texture is mirrored too
        U = U * np.array([-1.0, 1.0, 1.0])
    q = (table.U.reshape(-1, 3).astype(np.float64) @ cam.R.T + cam.t) @ cam.K.T
    xy = (q[:, :2] / q[:, 2:3]).reshape(224, 224, 2)
    in_photo = (xy > 3).all(2) & (xy < 246).all(2)
    plane = far & in_photo & (table.region == REGION_BACK_PLANE)
    assert plane.sum() > 5000 if r.settings.contour_blur is None else plane.sum() > 3000
    err = np.abs(view[plane].astype(np.float64) - plane_texture(U[plane])).max(1)
    assert np.median(err) < 4 and np.percentile(err, 95) < 12


def test_the_head_keeps_its_colour_in_the_view(scene_tables):
    """The other direction: the head and face of the view come from the head in the photo."""
    scene, tables = scene_tables
    photo, landmarks = synthetic_photo(scene, (0, 0, 0))
    r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False, mirror_back=False))
    view = r.render(photo, landmarks, "synthetic").views[0].image
    body = ~np.isin(tables[1].region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    inner = cv2.erode(body.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.median(view[inner][:, 2]) > 200


def test_contour_blur_softens_only_the_background_beside_the_head_of_turned_views(scene_tables):
    """render.contour_blur (25 px; off by default): in the 40-degree view, background pixels within the
    band beside the head's outline fade into the blurred view (softer: the plane's stripes there
    lose most of their contrast), fully on the nearer half of the band; face and head pixels,
    background beyond the band and the views turned less than 39 degrees are untouched."""
    from facesynth.render.destreak import CONTOUR_MIN_YAW

    scene, tables = scene_tables
    photo, landmarks = synthetic_photo(scene, (0, 0, 0))
    t22 = bake.bake_view(scene, 22.0)
    views = {}
    for band in (None, 25.0):
        r = render.Renderer([*tables, t22], render.RenderSettings(targets=[22, 40], aligned=False, symmetry=False,
                                                                  contour_blur=band, mirror_back=False))
        views[band] = {v.table_pose[0]: v.image for v in r.render(photo, landmarks, "synthetic").views}
    assert render.RenderSettings().contour_blur is None and 22.0 < CONTOUR_MIN_YAW <= 40.0
    assert np.array_equal(views[None][22.0], views[25.0][22.0])
    plain, soft = views[None][40.0], views[25.0][40.0]
    table = tables[1]
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    dist = cv2.distanceTransform(background.astype(np.uint8), cv2.DIST_L2, 3)  # px from the head
    changed = (plain != soft).any(2)
    assert not changed[~background].any()
    assert not changed[background & (dist > 26)].any()
    near = background & (dist > 2) & (dist < 12)
    assert near.sum() > 300 and changed[near].mean() > 0.9
    # there the view is (nearly) its blur: the stripes' detail is gone
    blurred = cv2.GaussianBlur(plain.astype(np.float32), (0, 0), 6.0)
    detail = lambda im: np.abs(im.astype(np.float32) - blurred)[near].mean()
    assert detail(plain) > 5 and detail(soft) < 0.4 * detail(plain)


# ---- the side of the head behind a turned face, borrowed from the frontal view (bake/borrow.py)

@pytest.fixture(scope="module")
def borrowed_tables():
    """Tables of the synthetic head at 55 and 75 deg: with the true points, and with the side
    of the head borrowed from the frontal view (bake.head_side 1)."""
    from synthetic import synthetic_face

    plain = synthetic_scene(ears=False)
    stretched = bake.scene_from_shape(synthetic_face(), ears=False, head_side=1.0, head_side_texture="stretch")[0]
    mirrored = bake.scene_from_shape(synthetic_face(), ears=False, head_side=1.0, head_side_texture="mirror")[0]
    return plain, {yaw: (bake.bake_view(plain, yaw), bake.bake_view(stretched, yaw), bake.bake_view(mirrored, yaw))
                   for yaw in (55, 75)}


def _column_coded_photo(scene):
    """A synthetic photo turned a little to the baked side (not mirrored), its head coloured by
    its own column (blue = x), so a view shows which photo column each pixel took."""
    photo, landmarks = synthetic_photo(scene, (5, 0, 0))
    head = photo[:, :, 2] > 200
    photo[head, 0] = np.broadcast_to(np.arange(250, dtype=np.uint8), (250, 250))[head]
    return photo, landmarks


def _render_one(table, yaw, photo, landmarks, **settings) -> np.ndarray:
    """float (H, W): the blue channel of the one view of `table` (soft symmetry off; `settings`:
    other render settings)."""
    r = render.Renderer([table], render.RenderSettings(targets=[yaw], aligned=False, symmetry=False, **settings))
    out = r.render(photo, landmarks, "synthetic")
    assert not out.flipped
    return out.views[0].image[:, :, 0].astype(np.float64)


def _band_rows(table, view, min_width=12):
    """Per row with face (60..160, every 4th): the view's values between the head's outline and
    the face (yaw > 0: left of the face)."""
    out = {}
    for row in range(60, 160, 4):
        reg = table.region[row]
        face = np.flatnonzero(reg == REGION_FACE)
        body = np.flatnonzero(np.isin(reg, (REGION_FACE, REGION_HEAD)))
        if len(face) and len(body) and face[0] - body[0] >= min_width:
            out[row] = view[row, body[0]:face[0]]
    return out


def test_borrowing_changes_only_the_side_of_the_head(borrowed_tables):
    _, tables = borrowed_tables
    for true, *borrowings in tables.values():
        for borrowed in borrowings:  # stretched, mirrored
            changed = np.isfinite(true.U).all(2) & (np.abs(true.U - borrowed.U).max(2) > 1e-4)
            assert changed.sum() > 300
            assert (true.region[changed] == REGION_HEAD).all()
            xs = np.nonzero(changed)[1]
            face_x = np.nonzero(true.region == REGION_FACE)[1]
            assert np.median(xs) < np.median(face_x)  # behind the face (yaw > 0: on its left)
            for a in ("region", "normal", "eye_mask", "landmarks_visible"):
                assert np.array_equal(getattr(true, a), getattr(borrowed, a), equal_nan=a == "normal")


@pytest.mark.parametrize("yaw", [55, 75])
def test_side_of_the_head_takes_evenly_spread_texture(borrowed_tables, yaw):
    """The side of the head behind a turned face, which a frontal photo sees edge-on or not at
    all: with the true points a row of it starts at the outline with points the photo cannot
    see (hidden by the front of the head, they take its colour: a fold, a second contour) and
    crowds the rest into the photo's thin strip at the outline (the smear); borrowed, it takes
    the frontal band between the head's outline and the face evenly, outline to face. The
    photo's head is coloured by its own column (blue = x), so the view shows which column
    each pixel took (`_column_coded_photo`)."""
    scene, tables = borrowed_tables
    photo, landmarks = _column_coded_photo(scene)
    stats = {}
    for name, table in zip(("true", "borrowed"), tables[yaw][:2]):  # bake.head_side_texture: stretch
        view = _render_one(table, yaw, photo, landmarks)
        even, folds = [], []
        for band in _band_rows(table, view).values():
            even.append((np.diff(band[2:]) >= -1).mean())  # 2 px of anti-aliased outline left out
            folds.append(band[:3].max() > band[-1] + 2)  # the outline took a column beyond the band's end
        assert len(even) >= 10
        stats[name] = (float(np.mean(even)), float(np.mean(folds)))
    assert stats["borrowed"][0] > 0.95 and stats["borrowed"][1] < 0.1, stats  # outline to face, no fold
    assert stats["true"][1] > 0.3, stats  # the hidden back of the head folds onto the front


@pytest.mark.parametrize("yaw", [55, 75])
def test_mirrored_side_of_the_head_keeps_the_photo_texture_scale(borrowed_tables, yaw):
    """bake.head_side_texture mirror: the band is repeated from the face outward
    at the frontal view's scale, mirrored at each end, instead of being spread once 2-8x wider
    (horizontal streaks). On the column-coded photo: every row still takes only columns of the
    stretched band's range (the frontal band between the head's outline and the face: never the
    background beyond the outline), runs through them several times as fast, turning back at
    the band's ends, and starts at the face with the column the face's edge has."""
    scene, tables = borrowed_tables
    photo, landmarks = _column_coded_photo(scene)
    _, stretched, mirrored = tables[yaw]
    bands_s = _band_rows(stretched, _render_one(stretched, yaw, photo, landmarks))
    bands_m = _band_rows(mirrored, _render_one(mirrored, yaw, photo, landmarks))
    assert len(bands_m) >= 10 and bands_m.keys() == bands_s.keys()
    inside, speed, turns, at_face = [], [], [], []
    for row, m in bands_m.items():
        s_ = bands_s[row]
        lo, hi = s_[2:].min(), s_[2:].max()  # 2 px of anti-aliased outline left out
        inside.append(((m[2:] >= lo - 2) & (m[2:] <= hi + 2)).mean())
        speed.append(np.abs(np.diff(m[2:])).mean() / max(np.abs(np.diff(s_[2:])).mean(), 1e-6))
        d = np.diff(m[2:])
        d = d[np.abs(d) > 0.5]
        turns.append(int((np.diff(np.sign(d)) != 0).sum()))
        at_face.append(abs(m[-1] - s_[-1]))
    assert np.mean(inside) > 0.97, inside
    assert np.median(speed) > 2.2, speed  # the photo's own texture scale, not a 2-8x stretch
    assert np.mean(np.array(turns) >= 1) > 0.9, turns  # mirrored at the band's ends
    assert np.median(at_face) <= 3, at_face  # continuous with the face's edge


def _band_tables(size=200):
    """A synthetic frontal view and a turned view (face on the right of a head), as label maps
    with rows 20..179 of face: the frontal band between the head's outline and the face is
    15 px wide on the temple rows (20..69), 3 px at the ear's height (70..119) and widens again
    to 15 px at the jaw's (120..179); the view's band is 45 px on every row. The frontal view's
    points are its own pixel coordinates (x, y, 0), so a borrowed point tells which frontal
    pixel it took; the view's true points are (0, 0, 1000)."""
    from facesynth.bake.borrow import FrontalView

    H = W = size
    rows = np.arange(H)
    band_f = np.where(rows < 70, 15, np.where(rows < 120, 3, 3 + (rows - 120) * 12 // 59))
    face_f = np.full(H, 50)
    reg_f, reg_v = np.zeros((H, W), np.uint8), np.zeros((H, W), np.uint8)
    for y in range(20, 180):
        reg_f[y, face_f[y] - band_f[y]:] = REGION_HEAD
        reg_f[y, face_f[y]:W - face_f[y]] = REGION_FACE
        reg_v[y, 10:] = REGION_HEAD
        reg_v[y, 55:150] = REGION_FACE
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    front = FrontalView(reg_f, np.stack([xs, ys, np.zeros_like(xs)], -1), np.eye(3), np.eye(3), np.zeros(3))
    U_v = np.broadcast_to(np.array([0.0, 0.0, 1000.0]), (H, W, 3)).copy()
    return reg_v, U_v, front, face_f, band_f


@pytest.mark.parametrize("texture", ["temple", "mirror"])
def test_temple_texture_repeats_no_ear_or_collar_down_the_side_of_the_head(texture):
    """bake.head_side_texture temple (the default): each row lays its own frontal band once at
    the face, as `mirror` does (the face's edge and the contrast beside the jaw unchanged), and
    the rest of the view's band takes the band of the temple rows (where it is wide: hair or
    skin) from 0.35 to 0.75 of it out from the face (no skin beside the temple repeated between
    locks of hair: chevrons; less of the wall beyond a narrower head), so what the band holds at the ear's height (3 px of ear, earring or
    glasses arm) or at the jaw's (the collar beside the chin) is not repeated along the row;
    `mirror` repeats it (the contrast the test also asserts). Synthetic label maps and points
    (`_band_tables`); only the points the fade from the face's first and last rows leaves alone."""
    from facesynth.bake.borrow import MIRROR_MIN_PERIOD, even_head_side

    reg_v, U_v, front, face_f, band_f = _band_tables()
    changed, pts = even_head_side(reg_v, U_v, front, 1.0, left=True, texture=texture)
    ys, xs = np.nonzero(changed)
    full = pts[:, 2] < 1e-6  # weight 1 (the fade from the face's top and bottom rows left out)
    near_chin = ys == 175  # 4 rows above the face's last: the first copy fades into the true points
    assert (pts[near_chin & (55 - 0.5 - xs < 8), 2] > 100).all()
    # the rest: `temple`'s points from the temple rows run on unfaded (a blend of two points
    # that far apart would sample the cheek between them); `mirror`'s fade too
    assert (pts[near_chin & (55 - 0.5 - xs > 16), 2] < 1e-6).all() == (texture == "temple")
    assert full.sum() > 3000 and (reg_v[ys, xs] == REGION_HEAD).all()
    ys, xs, src_x, src_y = ys[full], xs[full], pts[full, 0], pts[full, 1]
    d = 55 - 0.5 - xs  # view px from the face's edge
    copy = np.maximum(band_f[ys] - 0.5, MIRROR_MIN_PERIOD)  # the row's first copy (its band's length
    first, rest = d < copy - 3, d > copy  # is smoothed over a few rows: 3 px of margin)
    # the first copy is the row's own band, in the frontal band, from the face's edge outward
    assert np.allclose(src_y[first], ys[first], atol=0.01)
    assert ((src_x[first] >= face_f[ys[first]] - band_f[ys[first]] - 1) & (src_x[first] <= face_f[ys[first]])).all()
    temple = ys < 70
    assert (rest & ~temple).sum() > 1500
    if texture == "mirror":  # the ear's 3 px and the collar beside the chin, repeated along each row
        assert np.allclose(src_y[rest], ys[rest], atol=0.01)
        return
    # temple rows: as `mirror`, but only 0.35 .. 0.75 of the band beyond the first copy
    assert np.allclose(src_y[rest & temple], ys[rest & temple], atol=0.01)
    repeats = src_x[rest]
    # (the band's length is smoothed over a few rows near the ear's height: 2 px of margin)
    assert (repeats >= face_f[0] - 0.75 * 15 - 1).all() and (repeats <= face_f[0] - 0.35 * 15 + 2).all()
    assert np.ptp(repeats) > 0.3 * 15  # the part kept is laid on in full
    # rows below: the temple rows' band, reflected back into them (no jump between neighbouring rows)
    low = rest & ~temple
    assert ((src_y[low] >= 20 - 0.01) & (src_y[low] <= 69 + 0.01)).all()
    by_row = {y: src_y[low & (ys == y)][0] for y in np.unique(ys[low])}
    assert max(abs(by_row[y + 1] - by_row[y]) for y in by_row if y + 1 in by_row) <= 1.01
    # so a row at the ear's or the jaw's height crosses its own band at most once
    for y in (90, 110, 140, 150):
        on_row = (ys == y) & (src_y == y)
        assert 0 < on_row.sum() <= MIRROR_MIN_PERIOD + 1


# ---- the background a view turned back towards the camera uncovers (render.occlusion_fill)

@pytest.fixture(scope="module")
def disocclusion():
    """The synthetic scene's 55-degree table and a photo of the scene turned further round (68
    degrees): the view shows background in front of the face that the face hides in the photo."""
    scene = synthetic_scene(ears=False)
    table = bake.bake_view(scene, 55)
    photo, landmarks = synthetic_photo(scene, (68, 0, 0))
    return table, photo, landmarks


def _view(table, photo, landmarks, fill: bool, kernel: str = "auto"):
    r = render.Renderer([table], render.RenderSettings(targets=[55], aligned=False, symmetry=False,
                                                       occlusion_fill=fill, kernel=kernel, contour_blur=None))
    out = r.render(photo, landmarks, "synthetic")
    assert not out.flipped
    return out.views[0], r.tables[next(iter(r.tables))][table.shape_index]


@pytest.mark.parametrize("kernel", ["auto", "opencv"])
def test_background_the_face_hid_never_takes_the_face_colour(disocclusion, kernel):
    """The photo's camera is turned further than the target: without the fill, background pixels
    in front of the face copy the face (a second profile line); with it, none beyond the outline
    takes the head's red, and they show the plane's texture instead (its red is 25). (The last
    rows are left out: the photo's frame cuts the neck there, and beyond it the out-of-image fill
    carries the neck's colour whatever the view does.)"""
    table, photo, landmarks = disocclusion
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    outline = cv2.dilate((~background).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    far = background & ~outline
    far[-12:] = False
    before = _view(table, photo, landmarks, False, kernel)[0].image
    assert (before[far][:, 2] > 120).sum() > 300  # the ghost the fill removes
    after = _view(table, photo, landmarks, True, kernel)[0].image
    red = after[far][:, 2] > 120
    assert not red.any(), f"{red.sum()} background pixels took the head's red"
    changed = far & (np.abs(after.astype(int) - before.astype(int)).max(2) > 0)
    assert np.median(after[changed][:, 2]) < 60  # the plane's texture, not a flat grey


def test_hidden_samples_are_the_pixels_the_face_hides(disocclusion):
    """The mask: the background pixels whose photo sample lies on the head (the synthetic photo
    is red there) are the ones the fill moves (the depth grid is coarse and its silhouette grown,
    so a band beside the outline moves too), and where they move to the photo shows the plane."""
    from facesynth.render.occlusion import hidden_samples

    table, photo, landmarks = disocclusion
    view, prepared = _view(table, photo, landmarks, True)
    co = prepared.occlusion
    M = view.camera.P
    P = co.points.reshape(-1, 3).astype(np.float64)
    q = P @ M[:, :3].T + M[:, 3]
    xy = q[:, :2] / q[:, 2:3]
    inside = (xy > 0).all(1) & (xy < 249).all(1)
    ix = np.clip(np.rint(xy).astype(int), 0, 249)
    on_head = inside & (photo[ix[:, 1], ix[:, 0], 2] > 120)
    assert on_head.sum() > 300
    sel, new_xy, hidden = hidden_samples(co, M, 0.03, (250, 250), 25.0, None, kernel="auto")
    moved = np.zeros(len(P), bool)
    moved[sel] = True
    assert moved[on_head].mean() > 0.97  # every pixel that copies the head is moved
    assert hidden >= 0.9 * on_head.sum()
    assert moved.sum() < 4 * on_head.sum()  # and not much besides
    jx = np.clip(np.rint(new_xy).astype(int), 0, 249)
    assert (photo[jx[:, 1], jx[:, 0], 2] > 120).mean() < 0.02  # they sample the plane now
    # the numpy/OpenCV path finds the same pixels and the same samples (nearest cells by an exact
    # distance transform there, a two-pass propagation in C)
    sel2, xy2, hidden2 = hidden_samples(co, M, 0.03, (250, 250), 25.0, None, kernel="opencv")
    assert hidden2 == hidden
    both, i1, i2 = np.intersect1d(sel, sel2, return_indices=True)
    assert len(both) >= 0.98 * max(len(sel), len(sel2))
    assert np.median(np.abs(new_xy[i1] - xy2[i2]).max(1)) < 0.5


def test_occlusion_fill_never_mirrors_the_throat_out_under_the_chin(disocclusion, monkeypatch):
    """A real profile's throat stands in front of the generic neck. Painted white here below the
    chin (from the generic neck's front to just past the chin, down to the photo's frame) with a
    jaw line from the ear to the chin: without the neck in the fill's silhouette the fill takes
    the nearest photo pixels beyond it, the throat, and mirrors it out under the chin (the dark
    patch on UMIST profiles); with the lower jaw's hull swept down (`neck_points`) it does not."""
    from facesynth.render import occlusion

    table, photo, landmarks = disocclusion
    photo, landmarks = photo.copy(), landmarks.copy()
    chin = landmarks[8].copy()
    h = 1.3 * np.ptp(landmarks[17:, 1])
    ear = chin + (-0.45 * h, -0.3 * h)
    for k in range(4, 13):  # the synthetic face has no jaw points but the chin
        landmarks[k] = ear + (1 - abs(k - 8) / 4.0) * (chin - ear)
    head = photo[:, :, 2] > 120
    for y in range(int(chin[1]) + 1, photo.shape[0]):
        xs = np.flatnonzero(head[y])
        photo[y, (xs.max() if len(xs) else int(chin[0])):int(chin[0] + 8)] = 255
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))

    def throat_pixels() -> int:
        return int((background & (_view(table, photo, landmarks, True)[0].image.min(2) > 200)).sum())

    with_neck = throat_pixels()
    monkeypatch.setattr(occlusion, "neck_points", lambda *a, **k: np.empty((0, 2)))
    without = throat_pixels()
    assert without > 100, without  # the patch
    assert with_neck < 0.2 * without, (with_neck, without)


def test_neck_points_sweep_the_lower_jaw_down_inside_the_frame():
    """The neck's hull: the lower jaw's points (iBUG 4-12) and the same one face height down the
    head's vertical axis in the photo, clipped to the frame; nothing for a jaw stacked on a spot."""
    from facesynth.render.occlusion import neck_points, prepare_occluders

    U = np.zeros((4, 4, 3), np.float32)
    U[..., 0], U[..., 1] = np.meshgrid(np.linspace(-50, 50, 4), np.linspace(-60, 60, 4))
    occ = prepare_occluders(U, np.ones((4, 4), bool))
    M = np.array([[1.0, 0, 0, 100], [0, -1.0, 0, 100], [0, 0, 0, 1]])  # y up in the model, down in the photo
    lm = np.full((68, 2), np.nan)
    lm[27] = (100, 60)
    lm[4:13, 0] = np.linspace(60, 140, 9)
    lm[4:13, 1] = 150 + 20 * np.cos(np.linspace(-1.2, 1.2, 9))
    pts = neck_points(lm, M, occ, (200, 400))
    height = np.nanmax(lm[:, 1]) - np.nanmin(lm[:, 1])
    assert pts.shape == (18, 2)
    assert np.allclose(pts[:9], lm[4:13]) and np.allclose(pts[9:, 0], lm[4:13, 0])
    assert np.allclose(pts[9:, 1], lm[4:13, 1] + height)
    assert (neck_points(lm, M, occ, (200, 200))[:, 1] <= 199).all()  # held inside the frame
    lm[4:13] = (100, 170)
    assert len(neck_points(lm, M, occ, (200, 400))) == 0


def test_occlusion_fill_leaves_views_turned_further_than_the_photo(scene_tables):
    """A 40-degree view of a frontal photo uncovers nothing the face hid: unchanged."""
    scene, tables = scene_tables
    photo, landmarks = synthetic_photo(scene, (0, 0, 0))
    views = [render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False,
                                                           occlusion_fill=f)).render(photo, landmarks, "s").views[0]
             for f in (False, True)]
    assert np.array_equal(views[0].image, views[1].image)


@pytest.fixture(scope="module")
def less_turned_tables():
    scene = synthetic_scene(ears=False)
    return scene, {yaw: bake.bake_view(scene, yaw) for yaw in (0, 22)}


@pytest.mark.parametrize("target, side", [(0, 1), (0, -1), (22, 1), (22, -1)])
def test_a_view_much_less_turned_than_the_photo_shows_no_second_head(less_turned_tables, target, side):
    """A photo turned 38 degrees (either way; the 22-degree view mirrors the other) hides a wide strip of background behind the far side of the
    head; sampled as it is, the frontal and 22-degree views show the head's edge a second time
    beside the head (the double head of issue 13). With the fill those pixels show the plane's
    texture; a photo turned a few degrees is left as it was (its strip is a few px, and a fill
    would cut the person's own hair past the generic head)."""
    scene, tables = less_turned_tables
    table = tables[target]
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    outline = cv2.dilate((~background).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    far = background & ~outline
    far[-12:] = False  # the photo's frame cuts the neck: beyond it the out-of-image fill carries its colour

    def view(pose, fill, photo_yaw=False, kernel="auto"):
        photo, landmarks = synthetic_photo(scene, pose)
        r = render.Renderer([table], render.RenderSettings(targets=[target], aligned=False, symmetry=False,
                                                           occlusion_fill=fill, contour_blur=None, mirror_back=False,
                                                           kernel=kernel))
        v = r.render(photo, landmarks, "s").views[0]
        return r.view_yaw(v.camera) if photo_yaw else v.image

    before, after = view((38 * side, 0, 0), False), view((38 * side, 0, 0), True)
    ghost = far & (before[:, :, 2] > 120)
    assert ghost.sum() > 200  # the second head's edge
    red = after[far][:, 2] > 120
    assert red.sum() < 0.05 * ghost.sum(), f"{red.sum()} background pixels took the head's red"
    if side == 1:  # numpy and OpenCV's sampler: the same
        assert (view((38, 0, 0), True, kernel="opencv")[far][:, 2] > 120).sum() < 0.05 * ghost.sum()
    assert np.array_equal(view((6, 0, 0), False), view((6, 0, 0), True))
    # the fill looks only at the side of the head away from the photo's camera: every ghost
    # pixel is there, and so is about half of the background it could have looked at
    prepared = render.Renderer([table], render.RenderSettings(targets=[target])).tables
    pt = next(iter(prepared.values()))[table.shape_index]
    co, (y0, y1, x0, x1) = pt.occlusion, pt.warps["head+background"].box
    part = co.far_side(view((38 * side, 0, 0), True, photo_yaw=True))
    assert 0.3 < len(part.idx) / len(co.idx) < 0.7
    assert np.array_equal(co.idx[part.of_parent], part.idx)
    box = np.zeros((y1 - y0) * (x1 - x0), bool)
    box[part.idx] = True
    looked = np.zeros(table.region.shape, bool)
    looked[y0:y1, x0:x1] = box.reshape(y1 - y0, x1 - x0)
    assert looked[ghost].all()
    assert co.far_side(float(target)) is co  # a photo turned as the view: no side


def test_the_less_turned_fill_worked_out_once_matches_the_photos_own(less_turned_tables):
    """A view turned less than 40 degrees takes its fill from the table's, worked out once on the
    generic head for the nearest of a few turns (`ContextOcclusion.turned_fill`): for a photo of
    the synthetic head turned exactly that far, it moves the pixels the photo's own fill moves
    (`hidden_samples` with the photo's camera) to nearly the same photo pixels, on the plane."""
    from facesynth.render.occlusion import LESS_TURNED_BINS, hidden_samples

    scene, tables = less_turned_tables
    for target, turn in ((0, 30.0), (22, 15.0)):
        assert turn in LESS_TURNED_BINS
        photo, landmarks = synthetic_photo(scene, (target + turn, 0, 0))
        r = render.Renderer([tables[target]], render.RenderSettings(targets=[target], aligned=False, mirror_back=False))
        v = r.render(photo, landmarks, "s").views[0]
        co = next(iter(r.tables.values()))[tables[target].shape_index].occlusion
        photo_yaw = r.view_yaw(v.camera)
        assert abs(photo_yaw - (target + turn)) < 1.0
        tf = co.turned_fill(photo_yaw, 0.05)
        assert tf is co.turned_fill(photo_yaw + 1.0, 0.05)  # the same turn: made once
        assert tf.sel.dtype == np.uint16 and tf.planar.dtype == np.float32
        part = co.far_side(photo_yaw)
        sel, xy, _ = hidden_samples(part, v.camera.P, 0.05, (250, 250), 0.0, None)
        own = dict(zip(part.of_parent[sel].tolist(), xy))
        baked = dict(zip(tf.sel.tolist(), cv2.convertPointsFromHomogeneous(
            cv2.transform(np.ascontiguousarray(tf.points).reshape(-1, 1, 3), np.asarray(v.camera.P, np.float32))
        ).reshape(-1, 2)))
        both = set(own) & set(baked)
        assert len(both) > 0.8 * max(len(own), len(baked)) > 500
        # (the photo's camera is not the table's: its own distance and focal length, so a few px
        # of parallax between the two) ...
        gap = np.array([np.hypot(*(own[k] - baked[k])) for k in both])
        assert np.median(gap) < 3.0, np.median(gap)  # photo px
        # ... and the samples show the plane, never the head
        q = np.rint(np.array(list(baked.values()))).astype(int)
        inside = ((q >= 0) & (q < 250)).all(1)
        assert inside.mean() > 0.9
        assert (photo[q[inside, 1], q[inside, 0], 2] > 120).mean() < 0.02


def test_soft_symmetry_leaves_the_background_beside_the_head_to_the_fill(less_turned_tables, monkeypatch):
    """The frontal view of a photo turned 28 degrees whose person's hair stands a few px past the
    generic head's outline (painted white there, on both sides; the plane's red is 25, the head's
    green 40). Soft symmetry mirrors what the photo sees badly; were the background among it, the
    background the head hides on the far side would take the near side's, hair and all: a white
    arc beside the head (a second head's edge). With the occlusion fill on, that background is the
    fill's: the same with soft symmetry on as off; the face and head are still mirrored. (Soft
    symmetry alone: `symmetry_context`, which mirrors a band of it in full, is off here.)"""
    from facesynth.render import prepared, symmetry

    scene, tables = less_turned_tables
    table = tables[0]
    photo, landmarks = synthetic_photo(scene, (28, 0, 0))
    head = (photo[:, :, 2] > 120).astype(np.uint8)
    hair = (cv2.dilate(head, np.ones((7, 7), np.uint8)) > head) & (np.arange(250)[:, None] < landmarks[8, 1])
    photo[hair] = 230
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    outline = cv2.dilate((~background).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    far = background & ~outline
    far[:, :int(np.median(np.nonzero(~background)[1])) + 1] = False  # the side away from the photo's camera

    def view(symmetry, fill=True):
        r = render.Renderer([table], render.RenderSettings(targets=[0], aligned=False, symmetry=symmetry,
                                                           occlusion_fill=fill, mirror_back=False,
                                                           symmetry_context=False))
        return r.render(photo, landmarks, "s").views[0].image

    def hair_beside(im) -> int:
        return int(((im[:, :, 1] > 150) & (im[:, :, 2] > 150))[far].sum())

    plain, mirrored = view(False), view(True)
    assert np.array_equal(plain[background], mirrored[background])
    assert (plain[~background] != mirrored[~background]).any(1).sum() > 200  # the far side, mirrored
    monkeypatch.setattr(prepared, "SYMMETRY_REGIONS_FILLED", symmetry.SYMMETRY_REGIONS)  # the background mirrored too
    arc = hair_beside(view(True)) - hair_beside(mirrored)
    assert arc > 50, arc
    # without the fill soft symmetry is all that keeps the head's edge from being copied beside the
    # head (`test_a_view_much_less_turned_than_the_photo_shows_no_second_head`): it mirrors the background
    monkeypatch.undo()
    assert not np.array_equal(view(False, fill=False)[background], view(True, fill=False)[background])


def _hair_past_the_outline(photo: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """The photo with its person's hair standing a few px past the head's outline (white: the
    plane's red is 25, the head's 220), above the chin, as a real head's hair stands past the
    generic one."""
    head = (photo[:, :, 2] > 120).astype(np.uint8)
    hair = (cv2.dilate(head, np.ones((7, 7), np.uint8)) > head) & (np.arange(250)[:, None] < landmarks[8, 1])
    out = photo.copy()
    out[hair] = 230
    return out


@pytest.mark.parametrize("turn", [28, -22])
def test_a_frontal_view_of_a_turned_photo_mirrors_the_far_side_of_the_head(less_turned_tables, turn):
    """The frontal view of a photo turned 22-28 degrees (either way), whose person's hair stands
    past the generic head. Sampled as it is, the background beside the far side of the head shows
    the head's red a second time (the double head of issue 13) and the hair squeezed beside it;
    the occlusion fill would move that background but cut the hair past the outline in steps.
    With `symmetry_context` the head, a band of background beside it and the face's rim on the far
    side are the view's mirror image: no red beyond the outline, one hair arc a side, as wide as the
    near side's; the near side and the eyes are the view as without it; a photo turned 3 degrees
    is left alone."""
    from facesynth.render import context_mirror

    scene, tables = less_turned_tables
    table = tables[0]
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    outline = cv2.dilate((~background).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    W = table.region.shape[1]
    mid = int(np.median(np.nonzero(~background)[1]))
    cols = np.arange(W)[None, :]

    def view(pose, on=True, fill=True, symmetry=True):
        photo, landmarks = synthetic_photo(scene, pose)
        r = render.Renderer([table], render.RenderSettings(targets=[0], aligned=False, mirror_back=False,
                                                           symmetry_context=on, occlusion_fill=fill,
                                                           symmetry=symmetry))
        out = r.render(_hair_past_the_outline(photo, landmarks), landmarks, "s")
        return out.views[0].image, out.views[0]

    raw, _ = view((turn, 0, 0), on=False, fill=False, symmetry=False)
    mirrored, v = view((turn, 0, 0))
    side = 1 if v.camera.center[0] >= 0 else -1  # the photo's camera's side of the head (model x = view x)
    near_cols = (cols - mid) * side > 16  # past the fill's margin round the midline (`occlusion.SIDE_MARGIN`)
    far = background & ~outline & ((mid - cols) * side > 8)
    far[-12:] = False  # the frame cuts the neck: beyond it the out-of-image fill carries its colour
    red = lambda im: int(((im[:, :, 2] > 120) & (im[:, :, 1] < 100))[far].sum())  # noqa: E731
    assert red(raw) > 150  # the second head's edge
    assert red(mirrored) < 0.05 * red(raw), (red(mirrored), red(raw))
    # the near side as without the mirror (soft symmetry leaves it: the photo sees it better)
    assert np.array_equal(mirrored[np.broadcast_to(near_cols, far.shape)],
                          view((turn, 0, 0), on=False)[0][np.broadcast_to(near_cols, far.shape)])
    # where the weight is full the far side is the near side's mirror image, hair arc and all
    pt = next(iter(render.Renderer([table], render.RenderSettings(targets=[0])).tables.values()))[table.shape_index]
    cm = pt.context_mirror
    (y0, y1, x0, x1), w = context_mirror.context_weights(cm, v.camera.center, turn)
    full = np.zeros(far.shape, np.float32)
    full[y0:y1, x0:x1] = w
    whole = full > 0.999
    assert whole.sum() > 2000
    ys, xs = np.nonzero(whole)
    assert np.abs(mirrored[ys, xs].astype(int) - mirrored[ys, cm.mirror_sum - xs].astype(int)).max() <= 1
    white = lambda im, m: int(((im[:, :, 1] > 150) & (im[:, :, 2] > 150))[m].sum())  # noqa: E731
    near_bg = background & ~outline & np.broadcast_to(near_cols, far.shape)
    near_bg[-12:] = False
    assert white(mirrored, near_bg) > 50
    assert abs(white(mirrored, far) - white(mirrored, near_bg)) < 0.3 * white(mirrored, near_bg)
    # a photo turned 6 degrees: left as sampled
    eyes = np.asarray(table.eye_mask, bool)
    assert eyes.sum() > 50 and np.array_equal(mirrored[eyes], view((turn, 0, 0), on=False)[0][eyes])
    assert np.array_equal(view((3 * np.sign(turn), 0, 0))[0], view((3 * np.sign(turn), 0, 0), on=False)[0])


def test_only_frontal_tables_get_the_context_mirror(less_turned_tables):
    """`symmetry_context` needs the view to be its own mirror image, flipped: frontal tables only
    (yaw and roll 0), and only where soft symmetry is prepared."""
    _, tables = less_turned_tables
    r = render.Renderer(list(tables.values()), render.RenderSettings(symmetry_max_yaw=30.0))
    assert r.tables[(0.0, 0.0, 0.0)][tables[0].shape_index].context_mirror is not None
    assert r.tables[(22.0, 0.0, 0.0)][tables[22].shape_index].context_mirror is None
    for settings in (render.RenderSettings(symmetry=False), render.RenderSettings(symmetry_context=False),
                     render.RenderSettings(context="face")):
        assert render.Renderer([tables[0]], settings).tables[(0.0, 0.0, 0.0)][tables[0].shape_index].context_mirror \
            is None


@pytest.mark.parametrize("pitch, roll", [(0, 0), (-10, 0), (12, 0), (0, 5)])
def test_a_frontal_tables_mirror_image_is_its_own_view_flipped(pitch, roll):
    """`context_mirror` takes a pixel's mirror image (x -> -x) from the pixel mirrored about the
    principal point's column: exact for a frontal table at any pitch (its camera stands in the
    head's plane of symmetry), not for one rolled, which gets no mirror."""
    from facesynth.render import context_mirror
    from facesynth.render.prepared import prepare_table
    from facesynth.render.surface import project_points

    table = bake.bake_view(synthetic_scene(ears=False), 0.0, float(pitch), float(roll))
    U = np.asarray(table.U, np.float64)
    ok = np.isfinite(U).all(2)
    q = project_points(U * (-1.0, 1.0, 1.0), table.K, table.R, table.t)
    rows, cols = np.nonzero(ok)
    cm = prepare_table(table, context_mirror=True).context_mirror
    assert context_mirror.is_mirror_frontal(table.yaw, table.roll) == (roll == 0) == (cm is not None)
    flipped = np.abs(q[ok][:, 0] - (2.0 * table.K[0, 2] - cols)).max(), np.abs(q[ok][:, 1] - rows).max()
    if roll == 0:
        assert cm.mirror_sum == round(2.0 * table.K[0, 2])
        assert max(flipped) < 1e-3, flipped
    else:
        assert max(flipped) > 1.0  # a rolled view's mirror image is not its flip


def test_a_photo_turned_like_the_view_samples_the_true_side_of_the_head(borrowed_tables):
    """bake.head_side textures the side of the head behind a turned face with the frontal band
    for photos that do not see it; a photo turned about as far as the view sees that side itself
    (its ear and hair), so the render samples the true points there (`Renderer.with_true_side`):
    a 70-degree photo's 75-degree view equals the one of the table baked without borrowing on the
    borrowed pixels, and a near-frontal photo's view keeps the borrowed texture."""
    plain_scene, tables = borrowed_tables
    true_table, _, mirrored = tables[75]
    assert mirrored.side_index is not None and len(mirrored.side_index) > 100
    side = np.zeros(mirrored.size, bool)
    side.reshape(-1)[mirrored.side_index] = True
    assert not np.allclose(mirrored.U[side], true_table.U[side], atol=1e-3)  # it was borrowed
    restored = mirrored.with_true_side()
    assert np.array_equal(restored.U[side], true_table.U[side].astype(np.float32))
    assert np.array_equal(restored.U[~side], mirrored.U[~side], equal_nan=True)

    turned_photo, turned_lm = synthetic_photo(plain_scene, (70, 0, 0))
    head = turned_photo[:, :, 2] > 200
    turned_photo[head, 0] = np.broadcast_to(np.arange(250, dtype=np.uint8), (250, 250))[head]
    view_true = _render_one(true_table, 75, turned_photo, turned_lm)
    view_mirrored = _render_one(mirrored, 75, turned_photo, turned_lm)
    assert np.abs(view_mirrored[side] - view_true[side]).max() <= 2.0  # the photo's own side of the head

    photo, landmarks = _column_coded_photo(plain_scene)  # 5 degrees: does not see that side
    near = _render_one(mirrored, 75, photo, landmarks)
    far = _render_one(true_table, 75, photo, landmarks)
    assert np.abs(near[side] - far[side]).mean() > 5.0  # the borrowed texture stays


def test_true_side_from_sets_how_far_turned_a_photo_samples_its_own_side(borrowed_tables):
    """render.true_side_from: a photo turned 52 degrees keeps the borrowed side of the head in
    its 75-degree view when the bound is 60 degrees; from 45 (and at the default, 15) it samples
    its own side there, as the table baked without borrowing does, and nothing else in the view
    changes."""
    plain_scene, tables = borrowed_tables
    true_table, _, mirrored = tables[75]
    side = np.zeros(mirrored.size, bool)
    side.reshape(-1)[mirrored.side_index] = True
    photo, lm = synthetic_photo(plain_scene, (52, 0, 0))
    head = photo[:, :, 2] > 200
    photo[head, 0] = np.broadcast_to(np.arange(250, dtype=np.uint8), (250, 250))[head]
    true = _render_one(true_table, 75, photo, lm)
    from60 = _render_one(mirrored, 75, photo, lm, true_side_from=60.0)
    from45 = _render_one(mirrored, 75, photo, lm, true_side_from=45.0)
    assert np.abs(from45[side] - true[side]).max() <= 2.0
    assert np.abs(from60[side] - true[side]).mean() > 5.0
    assert np.array_equal(from60[~side], from45[~side])  # nothing else changes
    assert np.array_equal(_render_one(mirrored, 75, photo, lm), from45)  # the default, 15: its own side


def test_the_jaw_rows_never_take_the_band_of_the_faces_first_rows():
    """borrow.temple_rows: the rows below the temple rows take their band again, reflected back
    into them. The face's first rows are a cap of a few px, anywhere along the row, whose band is
    the forehead: a jaw row mapped there drew a line of forehead across the side of the head (one
    of the ten default shapes, at 40, 55 and 75 deg). The reflection turns at the first row whose
    face is TEMPLE_TOP_WIDTH of its widest."""
    from facesynth.bake.borrow import TEMPLE_TOP_WIDTH, temple_rows

    H, W = 160, 120
    face = np.zeros((H, W), bool)
    face[20, 90:92] = True  # the cap: 2 px right of centre
    face[21, 50:64] = True
    for y in range(22, 130):
        face[y, 30:90] = True
    band = np.zeros(H)
    band[20:130] = 40.0
    band[60:130] = 2.0  # below row 60 the frontal band is a few px: the ear's and the jaw's rows
    rows = np.zeros(H, bool)
    rows[20:130] = True
    out = temple_rows(face, band, rows)
    assert (out[20:60] == np.arange(20, 60)).all()  # the temple rows are their own
    width = face.sum(1)
    taken = out[60:130]
    assert (taken < 60).all() and (width[taken] >= TEMPLE_TOP_WIDTH * width.max()).all()
    assert np.abs(np.diff(taken)).max() <= 1  # continuous from row to row
    assert not (taken == 20).any()  # the 2 px cap


def test_tables_keep_the_true_points_of_the_borrowed_side(tmp_path, borrowed_tables):
    """The borrowed pixels' true points survive a save and load; a table without borrowing has none."""
    _, tables = borrowed_tables
    true_table, _, mirrored = tables[55]
    from facesynth.tables import LookupTable

    back = LookupTable.load(mirrored.save(tmp_path / "m.npz"))
    assert np.array_equal(back.side_index, mirrored.side_index)
    assert np.array_equal(back.side_points, mirrored.side_points)
    assert LookupTable.load(true_table.save(tmp_path / "t.npz")).side_index is None


# ---- hair or skin behind the jaw, chosen per photo (bake/borrow.py jaw_skin, render/jaw_side.py)

def test_jaw_rows_carry_the_jaws_own_skin_as_an_alternative():
    """`jaw_skin` marks the same pixels `even_head_side` changes: the temple rows as the hair's
    reference (no alternative), and below them (the ear's height to the chin) the first copy (what
    the photo shows beside the jaw) and the rest, whose alternative is the frontal face's own
    skin just inside its edge on the same row, faded in over `JAW_FADE_ROWS` rows below the
    temple rows; the right side of a face is the mirror image of the left."""
    from facesynth.bake.borrow import (JAW_FADE_ROWS, JAW_SKIN_BAND, JAW_SKIN_INSET, FrontalView, even_head_side,
                                       jaw_skin)
    from facesynth.tables import ROLE_BAND, ROLE_HAIR, ROLE_JAW

    reg_v, U_v, front, face_f, _ = _band_tables()
    changed, _ = even_head_side(reg_v, U_v, front, 1.0, left=True, texture="temple")
    ch, role, skin, wt = jaw_skin(reg_v, U_v, front, 1.0, left=True)
    assert np.array_equal(ch, changed)
    ys, xs = np.nonzero(ch)
    temple = ys < 70  # `_band_tables`: the frontal band is wide on rows 20..69
    assert (role[temple] == ROLE_HAIR).all() and np.isnan(skin[temple]).all() and (wt[temple] == 0).all()
    jaw = ~temple
    assert set(np.unique(role[jaw])) == {ROLE_BAND, ROLE_JAW}
    assert np.median(xs[role == ROLE_BAND]) > np.median(xs[role == ROLE_JAW])  # the band: next to the face
    assert np.isfinite(skin[jaw]).all()
    unfaded = jaw & (ys <= 179 - 24)  # rows the fade into the face's last row leaves alone
    assert np.allclose(skin[unfaded, 1], ys[unfaded], atol=0.01)  # the same row of the frontal view
    x0 = face_f[0] + 0.5 + JAW_SKIN_INSET
    assert ((skin[unfaded, 0] >= x0 - 0.01) & (skin[unfaded, 0] <= x0 + JAW_SKIN_BAND + 0.01)).all()  # inside the face
    assert (wt[ys == 70] < 0.05).all() and (wt[jaw & (ys >= 70 + JAW_FADE_ROWS)] == 1).all()
    assert np.all(np.diff([wt[ys == y].mean() for y in range(70, 70 + int(JAW_FADE_ROWS) + 1)]) >= 0)

    flipped = FrontalView(front.region[:, ::-1], front.U[:, ::-1], front.K, front.R, front.t)
    ch_r, role_r, skin_r, wt_r = jaw_skin(reg_v[:, ::-1], U_v[:, ::-1], flipped, 1.0, left=False)
    assert np.array_equal(ch_r, ch[:, ::-1])
    order = np.argsort(np.ravel_multi_index((ys, reg_v.shape[1] - 1 - xs), reg_v.shape))
    assert np.array_equal(role_r, role[order]) and np.allclose(wt_r, wt[order])
    assert np.allclose(skin_r, skin[order], equal_nan=True, atol=1e-4)


@pytest.mark.parametrize("band, hair, skin, background, expected", [
    ((40, 40, 60), (40, 40, 60), (90, 130, 200), (150, 150, 150), 0.0),  # long hair beside the jaw
    ((150, 150, 150), (40, 40, 60), (90, 130, 200), (150, 150, 150), 1.0),  # the wall: short hair
    ((85, 125, 195), (40, 40, 60), (90, 130, 200), (150, 150, 150), 1.0),  # the neck's skin
    ((40, 40, 60), (40, 40, 60), (90, 130, 200), (40, 40, 60), 0.5),  # dark hair on a dark wall: between
])
def test_the_photo_chooses_hair_or_skin_behind_the_jaw(band, hair, skin, background, expected):
    from facesynth.render.jaw_side import skin_share

    rng = np.random.default_rng(0)
    noisy = lambda c: np.clip(np.array(c) + rng.normal(0, 2, (50, 3)), 0, 255).astype(np.uint8)
    share = skin_share(noisy(band), noisy(hair), noisy(skin), noisy(background))
    assert share == pytest.approx(expected, abs=0.15)
    assert skin_share(noisy(band), noisy(hair), noisy(skin), np.zeros((0, 3), np.uint8)) <= share + 1e-6


@pytest.fixture(scope="module")
def temple_scene_tables():
    """The synthetic head baked with the default head side (``temple``) at 0 and 40 degrees."""
    from synthetic import synthetic_face

    scene = bake.scene_from_shape(synthetic_face(), ears=False, head_side=1.0, head_side_from=35.0,
                                  head_side_texture="temple")[0]
    return scene, [bake.bake_view(scene, yaw) for yaw in (0, 40)]


SKIN_BGR, HAIR_BGR, WALL_BGR = (70, 110, 210), (35, 30, 45), (170, 160, 120)


def _painted_photo(scene, short_hair: bool):
    """A near-frontal photo of the synthetic scene (5 degrees: not mirrored) painted by what each
    pixel sees: face skin, head hair (or, `short_hair`, the wall's colour on the head below the
    eyes: what a photo of a short-haired face shows beside the jaw), the back plane the wall."""
    photo, landmarks = synthetic_photo(scene, (5, 0, 0))
    K, R, t = bake.target_camera(5, 0, 0, PHOTO)
    C, d = pixel_rays(K, R, t, PHOTO.size)
    front = scene.for_yaw(0.0)
    tri, _ = bake.first_hits(front, C, d)
    region = front.tri_region[tri].reshape(250, 250)
    img = np.empty((250, 250, 3), np.uint8)
    img[:] = WALL_BGR
    img[region == REGION_HEAD] = HAIR_BGR
    img[region == REGION_FACE] = SKIN_BGR
    if short_hair:
        below_eyes = np.arange(250)[:, None] > landmarks[36:48, 1].max()
        img[(region == REGION_HEAD) & below_eyes] = WALL_BGR
    return img, landmarks


def test_a_short_haired_photo_gets_skin_behind_the_jaw_and_a_long_haired_one_keeps_the_hair(temple_scene_tables):
    """render.jaw_side match: a photo whose head beside the jaw is hair-coloured (long hair) keeps
    the bake's hair there, the view unchanged to the byte against ``hair``; one that shows the
    wall beside the jaw gets the jaw's skin, in its shade, on the jaw rows behind the face, the
    neck below it fading from the skin (no straight line at the chin's row), and nothing else
    changes; ``skin`` and the default ``auto`` lay the skin on either, the same to the byte."""
    scene, tables = temple_scene_tables
    assert tables[1].side_skin_points is not None
    views = {}
    for short in (False, True):
        photo, landmarks = _painted_photo(scene, short)
        for mode in ("hair", "match", "skin", "auto"):
            r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False,
                                                               jaw_side=mode))
            out = r.render(photo, landmarks, "synthetic")
            assert not out.flipped
            views[short, mode] = out.views[0].image.astype(np.float64)
    js = r.tables[(40.0, 0.0, 0.0)][tables[1].shape_index].jaw_side
    assert js is not None and len(js.skin_idx) > 200
    on = np.zeros(224 * 224, bool)
    on[js.skin_idx] = True
    assert js.under is not None and len(js.under.idx) > 50 and not on[js.under.idx].any()
    on[js.under.idx] = True
    on = on.reshape(224, 224)
    assert np.array_equal(views[False, "match"], views[False, "hair"])  # long hair: the hair stays
    for short in (False, True):
        assert np.array_equal(views[short, "auto"], views[short, "skin"])
    # the neck just below the skin takes most of the skin's colour, ten rows down none of it
    under = js.under
    first = under.idx[under.weight[:, 0] > 0.85]
    for key in ((True, "match"), (True, "skin")):
        before = views[key[0], "hair"].reshape(-1, 3)[first]
        after = views[key].reshape(-1, 3)[first]
        skin_colour = np.median(views[key].reshape(-1, 3)[under.last[0]], 0)
        assert np.median(np.abs(after - skin_colour).max(1)) < 0.5 * np.median(np.abs(before - skin_colour).max(1))
    assert (under.weight > 0).all() and under.weight.max() < 1.0
    for short in (False, True):
        assert np.array_equal(views[short, "match"][~on], views[short, "hair"][~on])
    full = js.skin_idx[js.skin_weight[:, 0] > 0.99]
    gain = js.skin_gain[js.skin_weight[:, 0] > 0.99]
    for key in ((True, "match"), (True, "skin"), (False, "skin")):
        got = views[key].reshape(-1, 3)[full]
        err = np.abs(got - gain * np.array(SKIN_BGR)).max(1)
        assert len(full) > 100 and np.median(err) < 12, key
        assert np.median(np.abs(views[key[0], "hair"].reshape(-1, 3)[full] - got).max(1)) > 40  # it changed
    # OpenCV's sampler (render.kernel opencv) makes the same choice and the same skin
    photo, landmarks = _painted_photo(scene, True)
    r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False, kernel="opencv",
                                                       jaw_side="match"))
    cv_view = r.render(photo, landmarks, "synthetic").views[0].image.astype(np.float64)
    assert np.median(np.abs(cv_view.reshape(-1, 3)[full] - views[True, "match"].reshape(-1, 3)[full]).max(1)) <= 2


def test_the_jaws_shade_on_the_skin_begins_below_the_ear(temple_scene_tables):
    """The skin behind the jaw lies in the jaw's shade (`jaw_side.neck_shade`), but only below the
    ear: in front of it the cheek runs on into the side of the head, and a shade there drew the
    face's edge as a dark crease from the ear down. Above the nose's base the skin keeps its
    colour; from the lower lip down the whole shade applies, darkest next to the face."""
    from facesynth.render.jaw_side import SHADE_EDGE, SHADE_FROM, neck_shade, prepare_jaw_side
    from facesynth.render.surface import project_points

    _, tables = temple_scene_tables
    t = tables[1]
    js = prepare_jaw_side(t)
    assert js is not None
    ya, yb = project_points(np.asarray(t.landmarks3d, np.float64)[list(SHADE_FROM)], t.K, t.R, t.t)[:, 1]
    assert yb - ya > 5
    rows = js.skin_idx // t.size[1]
    gain = js.skin_gain[:, 0]
    above, below = rows <= ya, rows >= yb
    assert above.sum() > 20 and below.sum() > 20
    assert np.allclose(gain[above], 1.0)
    dist = cv2.distanceTransform((np.asarray(t.region) != REGION_FACE).astype(np.uint8), cv2.DIST_L2, 3)
    d = dist.reshape(-1)[js.skin_idx[below]]
    assert np.allclose(gain[below], neck_shade(d), atol=1e-6)
    assert gain[below][d <= 1.5].max() < 1.0 - 0.8 * SHADE_EDGE  # dark next to the face
    between = ~above & ~below  # the shade fading in: between none and all of it
    full_shade = neck_shade(dist.reshape(-1)[js.skin_idx[between]])
    assert (gain[between] <= 1.0 + 1e-6).all() and (gain[between] >= full_shade - 1e-6).all()


def test_tables_keep_the_jaws_skin_alternative(tmp_path, temple_scene_tables):
    """The skin alternative survives a save and load, lines up with the borrowed pixels, and a
    table put back on its true side has none (nothing borrowed, nothing to choose)."""
    from facesynth.tables import ROLE_BAND, ROLE_HAIR, ROLE_JAW, LookupTable

    _, tables = temple_scene_tables
    t = tables[1]
    back = LookupTable.load(t.save(tmp_path / "t.npz"))
    for k in ("side_index", "side_role", "side_skin_weight"):
        assert np.array_equal(getattr(back, k), getattr(t, k)), k
    assert np.array_equal(back.side_skin_points, t.side_skin_points, equal_nan=True)
    n = len(back.side_index)
    assert back.side_role.shape == back.side_skin_weight.shape == (n,) and back.side_skin_points.shape == (n, 3)
    assert set(np.unique(back.side_role)) == {ROLE_BAND, ROLE_HAIR, ROLE_JAW}
    assert np.isfinite(back.side_skin_points[back.side_role != ROLE_HAIR]).all()
    true = back.with_true_side()
    assert true.side_skin_points is None and true.side_role is None
    assert LookupTable.load(tables[0].save(tmp_path / "f.npz")).side_skin_points is None  # frontal: no side


def test_a_real_short_haired_photo_gets_skin_behind_the_jaw_where_its_colours_read_as_hair(tmp_path, lfw_dir,
                                                                                              sfm_env):
    """King_Abdullah_II_0001 (short dark hair, the neck's shadow beside the jaw): `match` reads
    what lies beside his jaw as hair (a dark lock behind the jaw of his 55-degree view, the view
    there the same as ``hair``'s); the default lays the jaw's skin there, nearly as light as
    his face, on a real bake of the Surrey Face Model."""
    import dlib
    import face_recognition_models as frm

    import realjob

    tables = tmp_path / "tables"
    realjob.facesynth(["bake", "--out", str(tables), "--set", "bake.shapes=1", "--set", "bake.poses=[[55,0,0]]",
                       "--set", "bake.previews=false"], tmp_path / "cache", timeout=300)
    img = cv2.imread(str(lfw_dir / "images" / "King_Abdullah_II" / "King_Abdullah_II_0001.jpg"))
    rgb = np.ascontiguousarray(img[:, :, ::-1])
    face = max(dlib.get_frontal_face_detector()(rgb, 1), key=lambda r: r.area())
    shape = dlib.shape_predictor(frm.pose_predictor_model_location())(rgb, face)
    landmarks = np.array([(q.x, q.y) for q in shape.parts()], np.float64)
    views, table = {}, None
    for mode in ("auto", "match", "hair"):
        r = render.Renderer.from_folder(tables, render.RenderSettings(targets=[55], aligned=False, jaw_side=mode))
        out = r.render(img, landmarks, "King_Abdullah_II_0001")
        assert not out.flipped
        views[mode] = out.views[0].image.reshape(-1, 3)
        if mode == "auto":
            table = r.tables[out.views[0].table_pose][out.views[0].shape]
    behind = table.jaw_side.skin_idx[table.jaw_side.skin_weight[:, 0] > 0.99]
    assert len(behind) > 500

    def lightness(px):
        return np.median(cv2.cvtColor(px.reshape(-1, 1, 3), cv2.COLOR_BGR2LAB)[:, 0, 0].astype(np.float64))

    assert np.array_equal(views["match"][behind], views["hair"][behind])  # the colours chose the hair
    face_l = lightness(views["auto"][np.asarray(table.region).reshape(-1) == REGION_FACE])
    assert lightness(views["auto"][behind]) > lightness(views["hair"][behind]) + 30
    assert lightness(views["auto"][behind]) > 0.8 * face_l


def test_jaw_side_skin_is_refused_for_tables_without_the_alternative(tmp_path, borrowed_tables, temple_scene_tables):
    """render.jaw_side skin cannot be honoured by tables baked without the alternative (another
    head_side_texture, or older tables): refused before any work, naming the folder; auto renders
    them as they are."""
    from facesynth.errors import ConfigError
    from facesynth.render.renderer import check_tables

    _, tables = borrowed_tables
    old = tmp_path / "old"
    tables[55][2].save(old / "t55.npz")  # bake.head_side_texture mirror: no skin alternative
    with pytest.raises(ConfigError, match="jaw_side skin.*old"):
        check_tables(old, render.RenderSettings(targets=[55], jaw_side="skin"))
    check_tables(old, render.RenderSettings(targets=[55], jaw_side="auto"))
    new = tmp_path / "new"
    temple_scene_tables[1][1].save(new / "t40.npz")
    check_tables(new, render.RenderSettings(targets=[40], jaw_side="skin"))


def test_a_photo_makes_one_choice_for_all_its_views(temple_scene_tables):
    """The first view a `JawChoice` meets makes the choice and the others reuse it (one person,
    one hair style in every view of a photo): the long-haired photo's choice (hair), applied to the
    short-haired photo's view, leaves it as the hair; its own fresh choice gives the skin."""
    from facesynth.render.jaw_side import JawChoice, jaw_side_inplace
    from facesynth.render.warp import render_view

    scene, tables = temple_scene_tables
    r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False))
    table = r.tables[(40.0, 0.0, 0.0)][tables[1].shape_index]
    views = {}
    for short in (False, True):
        photo, landmarks = _painted_photo(scene, short)
        cam = r.render(photo, landmarks, "synthetic").views[0].camera
        src = r.source(photo)
        views[short] = (render_view(src, cam.P, table, symmetry=None, occlusion_grow=None), src, cam.P)
    choice = JawChoice("match")
    long_view, src, P = views[False]
    assert jaw_side_inplace(long_view.copy(), src, table.jaw_side, P, choice) == 0.0 and choice.share == 0.0
    short_view, src, P = views[True]
    reused = short_view.copy()
    assert jaw_side_inplace(reused, src, table.jaw_side, P, choice) == 0.0
    assert np.array_equal(reused, short_view)
    assert jaw_side_inplace(short_view.copy(), src, table.jaw_side, P, JawChoice("match")) == 1.0
    assert jaw_side_inplace(long_view.copy(), src, table.jaw_side, P, JawChoice("auto")) == 1.0  # the default: skin
    with pytest.raises(ValueError, match="jaw_side mode"):
        JawChoice("hair")


# ---- how far out the hair beside the temples reaches, read per photo (bake/borrow.py temple_reach,
# render/hair_reach.py)

def test_temple_pixels_carry_their_points_drawn_in_towards_the_face():
    """`temple_reach` marks the same pixels `even_head_side` changes: those from the temple rows'
    band (the temple rows, and the jaw rows past their own first copy) carry the fraction of the
    band their copy spans and their point drawn in to `REACH_MIN` of its distance from the face's
    edge, on the same frontal row; the jaw rows' own band carries none. The probe crosses the
    temple rows' bands from the face's edge to beyond the outline; the right side of a face is the
    mirror image of the left."""
    from facesynth.bake.borrow import PROBE_FRACTIONS, TEMPLE_INNER, FrontalView, even_head_side, temple_reach
    from facesynth.tables import REACH_MIN

    reg_v, U_v, front, face_f, band_f = _band_tables()
    changed, pts = even_head_side(reg_v, U_v, front, 1.0, left=True, texture="temple")
    ch, ext, short, prow, probe = temple_reach(reg_v, U_v, front, 1.0, left=True)
    assert np.array_equal(ch, changed)
    ys, xs = np.nonzero(ch)
    temple = ys < 70
    assert set(np.unique(ext[temple]).round(3)) == {1.0, TEMPLE_INNER}
    jaw_own = ~temple & (ext == 0)
    assert jaw_own.any() and np.isnan(short[jaw_own]).all()
    assert np.median(xs[jaw_own]) > np.median(xs[~temple & (ext > 0)])  # the own band: next to the face
    unfaded = (ext > 0) & (ys >= 20 + 24) & (ys <= 179 - 24)
    edge = face_f[0] - 0.5
    assert np.allclose(short[unfaded, 1], pts[unfaded, 1], atol=0.01)  # the same frontal row
    assert np.allclose(edge - short[unfaded, 0], REACH_MIN * (edge - pts[unfaded, 0]), atol=0.05)
    assert probe.shape[1:] == (len(PROBE_FRACTIONS), 3) and 2 <= probe.shape[0] <= 12
    assert (probe[..., 1] < 70).all() and (probe[..., 1] >= 20).all()  # the temple rows
    assert np.allclose(edge - probe[0, :, 0], PROBE_FRACTIONS * (band_f[20] - 0.5), atol=0.01)  # L: outline to edge
    assert prow.min() >= 0 and prow.max() <= probe.shape[0] - 1

    flipped = FrontalView(front.region[:, ::-1], front.U[:, ::-1], front.K, front.R, front.t)
    ch_r, ext_r, short_r, prow_r, probe_r = temple_reach(reg_v[:, ::-1], U_v[:, ::-1], flipped, 1.0, left=False)
    assert np.array_equal(ch_r, ch[:, ::-1])
    order = np.argsort(np.ravel_multi_index((ys, reg_v.shape[1] - 1 - xs), reg_v.shape))
    assert np.allclose(ext_r, ext[order]) and np.allclose(prow_r, prow[order])
    assert np.allclose(short_r, short[order], equal_nan=True, atol=1e-4)
    assert np.allclose(probe_r, probe, equal_nan=True)  # the same frontal points (the arrays, not the 3D, mirrored)


@pytest.mark.parametrize("hair_to, background, expected", [
    (0.5, (200, 128, 128), 0.5),   # flat hair: half the band, then the wall
    (1.5, (200, 128, 128), 1.0),   # a full head of hair, past the outline: as baked
    (0.2, (200, 128, 128), 0.3),   # the wall just beside the face: drawn in as far as it goes
    (0.5, (42, 130, 126), 1.0),    # hair and wall alike: cannot tell, as baked
])
def test_the_photo_reads_how_far_out_its_hair_reaches(hair_to, background, expected):
    from facesynth.bake.borrow import PROBE_FRACTIONS
    from facesynth.render.hair_reach import read_reach

    rng = np.random.default_rng(1)
    hair = np.array([40.0, 130, 125])
    row = np.where((PROBE_FRACTIONS <= hair_to + 1e-6)[:, None], hair, np.array(background, np.float64))
    lab = row[None] + rng.normal(0, 2, (8, len(PROBE_FRACTIONS), 3))
    seen = np.ones(lab.shape[:2], bool)
    seen[2, 5:9] = False  # nothing there
    rows, cols = np.nonzero(seen)
    reach = read_reach(lab[seen].astype(np.float32), rows, PROBE_FRACTIONS[cols].astype(np.float32), 8)
    assert reach.shape == (8,)
    assert np.allclose(reach, expected, atol=0.08), reach


def test_a_flat_haired_photo_has_no_wall_repeated_over_the_side_of_the_head(temple_scene_tables):
    """render.hair_reach auto: a photo whose hair beside the temples stops halfway to the generic
    head's outline (the wall beyond) gets a side of the head sampled only that far out: hair,
    where ``full`` repeats the wall between the copies; the rest of the view is unchanged, and a
    photo with hair out to the outline is left as baked."""
    from facesynth.render.hair_reach import HairReach

    scene, tables = temple_scene_tables
    assert tables[1].side_probe is not None
    photo, landmarks, hair_above, dist = _hair_above(scene, slice(36, 48))
    # flat hair: the hair's outer half beside the temples (above the eyes) painted as the wall
    flat = photo.copy()
    flat[hair_above & (dist <= 10)] = WALL_BGR
    views, reach = {}, {}
    for name, img in (("full hair", photo), ("flat hair", flat)):
        for mode in ("full", "auto"):
            r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False,
                                                               hair_reach=mode, jaw_side="hair"))
            views[name, mode] = r.render(img, landmarks, "synthetic").views[0].image.astype(np.float64)
    rs = r.tables[(40.0, 0.0, 0.0)][tables[1].shape_index].hair_reach
    assert rs is not None and len(rs.idx) > 200
    on = np.zeros(224 * 224, bool)
    on[rs.idx] = True
    on = on.reshape(224, 224)
    for name in ("full hair", "flat hair"):
        assert np.array_equal(views[name, "auto"][~on], views[name, "full"][~on])
    is_wall = lambda v: (np.abs(v.reshape(-1, 3)[rs.idx] - WALL_BGR).max(1) < 30).mean()
    assert is_wall(views["flat hair", "full"]) > 0.1
    assert is_wall(views["flat hair", "auto"]) < 0.5 * is_wall(views["flat hair", "full"])
    assert is_wall(views["full hair", "auto"]) <= is_wall(views["full hair", "full"]) + 0.01
    src = r.source(flat)
    choice = HairReach()
    from facesynth.render.hair_reach import hair_reach_inplace
    from facesynth.render.warp import render_view
    cam = r.render(flat, landmarks, "synthetic").views[0].camera
    table = r.tables[(40.0, 0.0, 0.0)][tables[1].shape_index]
    v = render_view(src, cam.P, table, symmetry=None, occlusion_grow=None)
    got = hair_reach_inplace(v, src, rs, cam.P, choice)
    assert got is choice.reach and 0.3 <= choice.reach.mean() < 0.9  # read once, kept for the photo's other views
    with pytest.raises(ValueError, match="hair_reach mode"):
        HairReach("full")


def test_tables_keep_the_temples_reach(tmp_path, temple_scene_tables):
    """The reach's arrays survive a save and load and line up with the borrowed pixels; a table put
    back on its true side has none."""
    from facesynth.tables import LookupTable

    _, tables = temple_scene_tables
    t = tables[1]
    back = LookupTable.load(t.save(tmp_path / "t.npz"))
    for k in ("side_reach_extent", "side_reach_row", "side_probe_fractions"):
        assert np.array_equal(getattr(back, k), getattr(t, k)), k
    for k in ("side_reach_points", "side_probe"):
        assert np.array_equal(getattr(back, k), getattr(t, k), equal_nan=True), k
    n = len(back.side_index)
    assert back.side_reach_extent.shape == back.side_reach_row.shape == (n,) and back.side_reach_points.shape == (n, 3)
    assert (back.side_reach_extent > 0).mean() > 0.5
    assert back.with_true_side().side_probe is None
    from dataclasses import replace

    from facesynth.render.hair_reach import prepare_hair_reach

    assert prepare_hair_reach(back) is not None
    old = replace(back, side_reach_extent=None, side_reach_points=None, side_reach_row=None, side_probe=None,
                  side_probe_fractions=None, crown_index=None)  # tables baked before the reach: as they were
    assert prepare_hair_reach(old) is None
    assert LookupTable.load(old.save(tmp_path / "old.npz")).side_probe is None


def test_only_what_looks_like_the_wall_counts_as_beyond_the_hair():
    """Skin next to the face (the generic face's edge inside the hairline), dark hair, then a grey
    wall: the dark hair is nearer the wall's colour than the skin's, but far from both, so it is
    head, not wall; the reach ends where the wall begins (no bald side of the head)."""
    from facesynth.bake.borrow import PROBE_FRACTIONS
    from facesynth.render.hair_reach import read_reach

    skin, hair, wall = (170.0, 140, 150), (40.0, 128, 128), (120.0, 128, 128)
    f = PROBE_FRACTIONS
    row = np.where((f <= 0.3)[:, None], skin, np.where((f <= 0.7)[:, None], hair, wall))
    lab = np.broadcast_to(row, (6,) + row.shape).reshape(-1, 3).astype(np.float32)
    reach = read_reach(lab, np.repeat(np.arange(6), len(f)), np.tile(f, 6).astype(np.float32), 6)
    assert np.allclose(reach, 0.7, atol=0.06), reach


# ---- the crown's hair volume over a bald or close-cropped head (bake/borrow.py crown_reach,
# render/hair_reach.py)

def test_crown_pixels_carry_their_rays_from_the_bridge_of_the_nose(temple_scene_tables):
    """A turned table's crown: head pixels above the face whose true points the frontal camera sees
    beyond the face's top edge, each with the frontal points at that edge and inside it on its ray
    from the bridge of the nose, how far out it lies, its share of the layout (fading out towards
    the temples) and its ray among the probe's; the probe runs along those rays from inside the
    face's edge to beyond the head's outline."""
    from facesynth.bake.borrow import CROWN_FRACTIONS, CROWN_INNER, CROWN_RAYS, CROWN_SECTOR

    scene, tables = temple_scene_tables
    t = tables[1]
    assert tables[0].crown_index is None  # the frontal view borrows nothing
    n = len(t.crown_index)
    assert n > 300
    region = np.asarray(t.region).reshape(-1)
    assert (region[t.crown_index] == REGION_HEAD).all()
    for k in ("crown_edge", "crown_inner"):
        assert getattr(t, k).shape == (n, 3) and np.isfinite(getattr(t, k)).all(), k
    assert (t.crown_fraction > 0).all() and (t.crown_inner_fraction > 0).all()
    assert (t.crown_inner_fraction <= CROWN_INNER + 1e-6).all()
    assert ((t.crown_weight >= 0) & (t.crown_weight <= 1)).all() and (t.crown_weight == 1).mean() > 0.5
    assert ((t.crown_keep >= 0) & (t.crown_keep <= 1)).all()
    off_side = ~np.isin(t.crown_index, t.side_index)
    assert off_side.any() and (t.crown_keep[off_side] == 1).all()
    assert t.crown_ray.min() >= 0 and t.crown_ray.max() <= len(CROWN_RAYS) - 1
    assert t.crown_probe.shape == (len(CROWN_RAYS), len(CROWN_FRACTIONS), 3)
    assert np.array_equal(t.crown_probe_fractions, CROWN_FRACTIONS.astype(np.float32))
    # frontal camera: the edge points lie on the face's top edge, above the bridge of the nose
    K, R, tt = bake.target_camera(0, 0, 0, bake.ViewSpec())
    q = (np.asarray(t.crown_edge, np.float64) @ R.T + tt) @ K.T
    xy = q[:, :2] / q[:, 2:3]
    front = np.asarray(tables[0].region) == REGION_FACE
    dist_out = cv2.distanceTransform((~front).astype(np.uint8), cv2.DIST_L2, 3)
    dist_in = cv2.distanceTransform(front.astype(np.uint8), cv2.DIST_L2, 3)
    x, y = np.clip(xy.round().astype(int), 0, 223).T
    assert np.median(np.maximum(dist_out[y, x], dist_in[y, x])) <= 1.5
    q27 = (np.asarray(scene.landmarks3d, np.float64)[27] @ R.T + tt) @ K.T
    assert (xy[:, 1] < q27[1] / q27[2]).all()
    assert CROWN_SECTOR[0] < CROWN_SECTOR[1] < 90


@pytest.mark.parametrize("reach", [0.0, 0.3, 0.7, 1.0])
def test_the_crown_is_laid_out_of_what_lies_within_the_reach(reach):
    """Within the reach each crown pixel keeps its own place; beyond it the layout runs back in,
    through the face's top edge, to the inner point and out again: always within the reach and the
    inner depth, continuous, and moving by the pixel's own step (the photo's texture scale)."""
    from facesynth.render.hair_reach import crown_layout

    f = np.linspace(0.001, 1.2, 600).astype(np.float32)
    inner = np.full_like(f, 0.6)
    u = crown_layout(f, np.full_like(f, reach), inner)
    assert np.allclose(u[f <= reach], f[f <= reach])
    assert (u <= reach + 1e-5).all() and (u >= -0.6 - 1e-5).all()
    step = np.abs(np.diff(u))
    assert step.max() <= (f[1] - f[0]) * 1.01  # no jump: mirrored, never wrapped
    assert np.isclose(step, f[1] - f[0], atol=1e-4).mean() > 0.98  # but where it turns
    beyond = f > reach + 0.01
    assert (u[beyond] < f[beyond]).all()  # drawn in: the wall beyond the reach is never sampled


@pytest.mark.skipif(not native.available("reach"), reason="facesynth.render._kernels is not built")
def test_the_crown_kernel_moves_the_points_as_the_numpy_path():
    """native.crown_move (one C pass) and hair_reach._crown_shift (numpy) move every crown pixel
    alike, the second fold (a pixel beyond two reach-and-inner spans) and pixels within the
    reach (unmoved) included; pixels after the crown's columns are left alone."""
    from types import SimpleNamespace

    from facesynth.render.hair_reach import _crown_shift

    rng = np.random.default_rng(3)
    n, extra, rays = 3000, 500, 9
    pos = rng.uniform(0, rays - 1, n).astype(np.float32)
    ray0 = np.floor(pos).astype(np.int64)
    rs = SimpleNamespace(fraction=rng.uniform(0.001, 1.5, n).astype(np.float32),
                         inner_fraction=rng.uniform(0.05, 1.0, n).astype(np.float32),
                         ray0=ray0, ray1=np.minimum(ray0 + 1, rays - 1), ray_w=(pos - ray0).astype(np.float32),
                         out_way=rng.normal(0, 20, (3, 1, n)).astype(np.float32),
                         in_way=rng.normal(0, 20, (3, 1, n)).astype(np.float32))
    reach = rng.uniform(0.0, 1.0, rays).astype(np.float32)
    reach[4] = 0.02  # pixels on these rays fold more than once
    base = rng.normal(0, 50, (3, 1, n + extra)).astype(np.float32)
    expected = base.copy()
    expected[..., :n] += _crown_shift(rs, reach)
    moves = (expected != base).any(axis=(0, 1))
    assert 0.3 < moves[:n].mean() < 0.9
    idx = np.arange(n + extra, dtype=np.int64) * 7
    for limit in (n, 1200):  # the crown alone; a crown whose pixels from 1200 on are the temples' too
        got = base.copy()
        k, moved = native.crown_move(got, limit, rs.fraction, rs.inner_fraction, rs.ray0, rs.ray1, rs.ray_w,
                                     rs.out_way, rs.in_way, reach, idx)
        kept = np.flatnonzero(moves[:limit])  # packed in order: only the pixels that move
        assert k == len(kept) and np.array_equal(moved, idx[kept])
        assert np.allclose(got[..., :k], expected[..., kept], atol=1e-3)
        assert np.allclose(got[..., limit:], expected[..., limit:], atol=1e-3)  # in place from limit on
        assert np.array_equal(got[..., n:], base[..., n:])


def test_a_dark_wall_counts_over_the_crown_only_beyond_a_long_scalp():
    """Over the crown the reference is the forehead's skin. Before a wall darker than the skin, a
    short read is a hairline (dark hair that looks like the wall, which would turn a dark-haired
    head bald) and the crown is left as baked; a bald scalp that runs far over the face's edge is
    read. Before a wall lighter than the skin, even a short read stands (hair is darker)."""
    from facesynth.render.hair_reach import CROWN_NEAR, CROWN_SCALP, read_reach

    f = np.linspace(-1.0, 1.5, 41).astype(np.float32)
    rays = 9
    skin, dark_hair, dark_wall, light_wall = (190.0, 140, 145), (60.0, 128, 130), (70.0, 128, 128), (235.0, 128, 128)

    def read(scalp_to, beyond, wall):
        row = np.where((f <= scalp_to)[:, None], skin, np.where((f <= 1.0)[:, None], beyond, wall))
        lab = np.broadcast_to(row, (rays,) + row.shape).reshape(-1, 3).astype(np.float32)
        return read_reach(lab, np.repeat(np.arange(rays), len(f)), np.tile(f, rays), rays, near=CROWN_NEAR,
                          floor=0.0, dark_wall_reach=CROWN_SCALP)

    assert np.all(read(0.15, dark_hair, dark_wall) == 1.0)  # a hairline before a dark wall: as baked
    bald = read(0.8, dark_wall, dark_wall)  # a bald scalp out to 0.8 before the same wall
    assert np.allclose(bald, 0.8, atol=0.07), bald
    short = read(0.15, light_wall, light_wall)  # a short read before a light wall stands
    assert np.allclose(short, 0.15, atol=0.07), short


def _hair_above(scene, points: slice):
    """The near-frontal painted photo, its landmarks, its hair above the landmarks `points`
    (bool (H, W)) and each pixel's distance to the wall (px)."""
    photo, landmarks = _painted_photo(scene, False)
    wall = (photo == WALL_BGR).all(2)
    dist = cv2.distanceTransform((~wall).astype(np.uint8), cv2.DIST_L2, 3)
    above = np.arange(photo.shape[0])[:, None] < landmarks[points, 1].min()
    return photo, landmarks, (photo == HAIR_BGR).all(2) & above, dist


def _bald_photo(scene):
    """The near-frontal painted photo with a bald head: skin on the face and on the head above the
    eyes out to the middle of the generic hair volume over the crown, the wall beyond it (what
    a photo of a head smaller than the generic outline shows there)."""
    photo, landmarks, head_above, dist = _hair_above(scene, slice(17, 27))
    bald = photo.copy()
    bald[head_above] = SKIN_BGR
    bald[head_above & (dist <= 7)] = WALL_BGR
    return bald, landmarks


def test_a_bald_photo_has_no_wall_over_the_crown(temple_scene_tables):
    """render.hair_reach auto: a bald photo's turned view lays the crown out of its scalp (skin),
    where ``full`` shows a dome of the wall over the head; pixels off the reach's are unchanged,
    and a photo with hair out to the outline keeps its crown as baked. The photo reads the
    crown's reach once, below 1 over the bald top."""
    from facesynth.render.hair_reach import HairReach, hair_reach_inplace
    from facesynth.render.warp import render_view

    scene, tables = temple_scene_tables
    bald, landmarks = _bald_photo(scene)
    full_hair, _ = _painted_photo(scene, False)
    views = {}
    for name, img in (("bald", bald), ("hair", full_hair)):
        for mode in ("full", "auto"):
            r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False,
                                                               hair_reach=mode, jaw_side="hair"))
            views[name, mode] = r.render(img, landmarks, "synthetic").views[0].image.astype(np.float64)
    table = r.tables[(40.0, 0.0, 0.0)][tables[1].shape_index]
    rs = table.hair_reach
    crown = rs.idx[rs.share >= 0.99]
    assert len(crown) > 200
    on = np.zeros(224 * 224, bool)
    on[rs.idx] = True
    for name in ("bald", "hair"):
        assert np.array_equal(views[name, "auto"].reshape(-1, 3)[~on], views[name, "full"].reshape(-1, 3)[~on])
    is_wall = lambda v: (np.abs(v.reshape(-1, 3)[crown] - WALL_BGR).max(1) < 30).mean()
    assert is_wall(views["bald", "full"]) > 0.2
    assert is_wall(views["bald", "auto"]) < 0.25 * is_wall(views["bald", "full"])
    assert is_wall(views["hair", "auto"]) <= is_wall(views["hair", "full"]) + 0.01
    src = r.source(bald)
    cam = r.render(bald, landmarks, "synthetic").views[0].camera
    choice = HairReach()
    v = render_view(src, cam.P, table, symmetry=None, occlusion_grow=None)
    hair_reach_inplace(v, src, rs, cam.P, choice)
    assert choice.crown is not None and choice.crown.min() < 0.8
    before = choice.crown
    hair_reach_inplace(v, src, rs, cam.P, choice)
    assert choice.crown is before  # read once, kept for the photo's other views


def test_tables_keep_the_crown_and_its_true_side_twin_keeps_the_layout(tmp_path, temple_scene_tables):
    """The crown's arrays survive a save and load; a table put back on its true side keeps them,
    on the true points alone (the photo sees its own side: the crown's wall is still the wall); the
    renderer's true-side table draws the crown in, not the temples; tables baked before the crown
    read the temples' reach alone, as they did."""
    from dataclasses import replace

    from facesynth.render.hair_reach import prepare_hair_reach
    from facesynth.tables import LookupTable

    _, tables = temple_scene_tables
    t = tables[1]
    back = LookupTable.load(t.save(tmp_path / "t.npz"))
    for k in ("crown_index", "crown_edge", "crown_inner", "crown_inner_fraction", "crown_fraction", "crown_weight",
              "crown_keep", "crown_ray", "crown_probe_fractions"):
        assert np.array_equal(getattr(back, k), getattr(t, k)), k
    assert np.array_equal(back.crown_probe, t.crown_probe, equal_nan=True)
    true = back.with_true_side()
    assert np.array_equal(true.crown_index, back.crown_index) and (true.crown_keep == 1).all()
    twin = prepare_hair_reach(back, true_side=True)
    assert twin is not None and twin.temple_probe is None and twin.crown_probe is not None
    assert np.array_equal(twin.idx, np.asarray(back.crown_index))
    assert np.allclose(twin.base.reshape(3, -1).T, np.asarray(true.U).reshape(-1, 3)[twin.idx])
    both = prepare_hair_reach(back)
    assert both.temple_probe is not None and np.isin(back.crown_index, both.idx).all()
    old = replace(back, **{k: None for k in ("crown_index", "crown_edge", "crown_inner", "crown_inner_fraction",
                                             "crown_fraction", "crown_weight", "crown_keep", "crown_ray",
                                             "crown_probe", "crown_probe_fractions")})
    rs = prepare_hair_reach(old)
    assert rs.crown_probe is None and (rs.share == 0).all()
    assert prepare_hair_reach(old, true_side=True) is None
    assert LookupTable.load(old.save(tmp_path / "old.npz")).crown_index is None


# ---- the revealed cheek's stretched rows (render.stretch_smooth)

@pytest.fixture(scope="module")
def striped_turned():
    """The synthetic scene's 75- and 22-degree tables and a frontal photo of it whose head is striped
    across its rows (2 px dark, 2 px light): every photo row keeps its own shade, as a photo's rows
    do at the face's edge, where a turned view stretches each along the row into a streak."""
    scene = synthetic_scene(ears=False)
    tables = [bake.bake_view(scene, yaw) for yaw in (22, 75)]
    photo, landmarks = synthetic_photo(scene, (0, 0, 0))
    head = photo[:, :, 2] > 120
    dark = head & ((np.arange(250) // 2) % 2 == 0)[:, None]
    photo[dark] = (20, 20, 120)
    return tables, photo, landmarks


def _striped_views(tables, photo, landmarks, target, **settings):
    r = render.Renderer(tables, render.RenderSettings(targets=[target], aligned=False, mirror_back=False, **settings))
    out = r.render(photo, landmarks, "s")
    view = out.views[0]
    return view.image, r.tables[view.table_pose][view.shape], view.camera


@pytest.mark.parametrize("kernel", ["auto", "opencv"])
def test_stretched_rows_of_the_revealed_cheek_are_smoothed_across_only(striped_turned, kernel):
    """In the 75-degree view of the frontal photo, the face pixels the view shows stretched along the
    row (more than 2 view px per photo px, against the column's: the cheek towards the ear) lose
    most of their stripes' contrast from row to row; every other pixel keeps its colour exactly
    (the face the photo shows well, the head, the background); the 22-degree view is not touched."""
    tables, photo, landmarks = striped_turned
    on, _, cam = _striped_views(tables, photo, landmarks, 75, kernel=kernel)
    off, _, _ = _striped_views(tables, photo, landmarks, 75, kernel=kernel, stretch_smooth=None)
    assert render.RenderSettings().stretch_smooth == 2.0
    table = tables[1]
    changed = (on != off).any(2)
    face = table.region == REGION_FACE
    assert changed.sum() > 300 and not changed[~face].any()
    # the stretch of each face pixel along its row, read from where the camera projects its points
    U = table.U.astype(np.float64)
    q = (U.reshape(-1, 3) @ cam.P[:, :3].T + cam.P[:, 3])
    x = (q[:, 0] / q[:, 2]).reshape(U.shape[:2])
    y = (q[:, 1] / q[:, 2]).reshape(U.shape[:2])
    along = np.abs(np.gradient(x, axis=1))
    down = np.abs(np.gradient(y, axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        stretch = down / along
    inner = face & (cv2.erode(face.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    strong, weak = inner & (stretch > 3.5), inner & (stretch < 1.5)  # (the synthetic face: 3.5x at most on 5 %)
    assert strong.sum() > 150 and weak.sum() > 2000
    assert changed[strong].mean() > 0.95 and changed[weak].mean() < 0.02

    def row_contrast(img, where):  # mean colour change from one row to the next
        d = np.abs(np.diff(img.astype(np.float64)[:, :, 2], axis=0))
        return d[where[:-1] & where[1:]].mean()

    assert row_contrast(off, strong) > 20  # the photo's stripes, each row a streak
    assert row_contrast(on, strong) < 0.25 * row_contrast(off, strong)
    # a view turned less than 35 degrees reveals no cheek: left as sampled
    near, _, _ = _striped_views(tables, photo, landmarks, 22, kernel=kernel)
    assert np.array_equal(near, _striped_views(tables, photo, landmarks, 22, kernel=kernel, stretch_smooth=None)[0])


def test_stretched_rows_the_c_pass_and_numpy_agree(striped_turned):
    """The C pass (``kernel: auto``) and the numpy/OpenCV path smooth the same pixels to within one
    grey level."""
    from facesynth.render import destreak, native

    if not native.available("rows"):
        pytest.skip("facesynth's C kernels are not built here")
    tables, photo, landmarks = striped_turned
    off, _, cam = _striped_views(tables, photo, landmarks, 75, stretch_smooth=None)
    table = _striped_views(tables, photo, landmarks, 75)[1]  # prepared with the stretch's data
    views = {}
    for kernel in ("auto", "opencv"):
        views[kernel] = destreak.smooth_stretched_rows_inplace(off.copy(), table.row_stretch, cam.P, 2.0, kernel)
    assert (views["auto"] != off).any(2).sum() > 300
    assert np.abs(views["auto"].astype(int) - views["opencv"]).max() <= 1
    assert np.array_equal((views["auto"] != off).any(2), (views["opencv"] != off).any(2)) or \
        ((views["auto"] != off).any(2) ^ (views["opencv"] != off).any(2)).sum() < 20
