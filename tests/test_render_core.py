"""The render's functional core (facesynth.render: source, prepared, warp, symmetry, aligned, ...)
on a synthetic head (no download): round trip through a known camera, projection, fills, soft
symmetry and its eye mask, in-plane alignment, target choice."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from facesynth import ibug
from facesynth.errors import ConfigError
from facesynth.render import aligned, camera, destreak, native, prepared, source, stage, symmetry, targets, warp
from facesynth.tables import REGION_FACE

IN_SIZE = 320


def texture(U: np.ndarray, bg=(90, 110, 130)) -> np.ndarray:
    """A smooth procedural colour of each 3D point (mm): uint8 BGR, `bg` where U is NaN."""
    x, y, z = U[..., 0], U[..., 1], U[..., 2]
    img = np.stack([128 + 90 * np.sin(x / 9.0 + 0.3 * z / 9.0),
                    128 + 90 * np.cos(y / 11.0 - x / 23.0),
                    128 + 90 * np.sin((x + y + z) / 13.0)], -1)
    img = np.where(np.isfinite(img), img, np.array(bg, np.float64))
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    from synthetic import synthetic_scene

    return synthetic_scene()


@pytest.fixture(scope="module")
def frontal(scene):
    from facesynth.bake import bake_view

    return bake_view(scene, 0.0)


def input_view(scene, yaw, pitch=0.0, roll=0.0):
    """A photo of the textured synthetic head from a known camera, and its exact landmarks."""
    from facesynth.bake import ViewSpec, bake_view

    spec = ViewSpec(size=(IN_SIZE, IN_SIZE), focal=camera.DEFAULT_FOCAL * IN_SIZE, distance=1000.0)
    t = bake_view(scene, yaw, pitch, roll, spec)
    cam = camera.Camera(K=t.K, R=t.R, t=t.t)
    lm = cam.project(np.nan_to_num(scene.landmarks3d)).astype(np.float32)
    return t, texture(t.U), lm


def visible_in(table_in, U: np.ndarray, tol: float = 1.5) -> np.ndarray:
    """bool (H, W): the points U (H, W, 3) are the first surface the input camera sees."""
    cam = camera.Camera(K=table_in.K, R=table_in.R, t=table_in.t)
    q = cam.project(np.nan_to_num(U.reshape(-1, 3)))
    qi = np.rint(q).astype(int)
    h, w = table_in.size
    ok = (qi[:, 0] >= 0) & (qi[:, 0] < w) & (qi[:, 1] >= 0) & (qi[:, 1] < h) & np.isfinite(U.reshape(-1, 3)).all(1)
    seen = np.full(len(q), np.nan)
    seen[ok] = np.linalg.norm(table_in.U[qi[ok, 1], qi[ok, 0]] - U.reshape(-1, 3)[ok], axis=1)
    return (seen < tol).reshape(U.shape[:2])


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    return 10 * np.log10(255.0 ** 2 / max(np.mean(d ** 2), 1e-12))


def test_round_trip_through_a_known_camera(scene, frontal):
    """Photo at yaw 25: the pose comes back within 2 deg and the frontal render matches a
    direct frontal render of the same texture on the face pixels the photo shows."""
    t_in, img, lm = input_view(scene, 25.0, 4.0)
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm, frontal, t_in.K, max_error=0.05)
    assert abs(cam.yaw - 25.0) < 2.0 and abs(cam.pitch - 4.0) < 2.0 and abs(cam.roll) < 2.0
    src = source.prepare_source(img, "cubic")
    out = warp.render_view(src, cam.P, pt, "head+background", "cubic")
    direct = texture(frontal.U)
    mask = (frontal.region == REGION_FACE) & visible_in(t_in, frontal.U)
    assert mask.sum() > 5000
    assert psnr(out, direct, mask) > 32.0
    lin = warp.render_view(source.prepare_source(img, "linear"), cam.P, pt, "head+background", "linear")
    assert psnr(lin, direct, mask) > 30.0
    ocv = warp.render_view(source.prepare_source(img, "cubic"), cam.P, pt, "head+background", "cubic",
                           kernel="opencv")
    assert psnr(ocv, direct, mask) > 32.0


needs_kernel = pytest.mark.skipif(not native.available("sampling"), reason="the fused kernel (facesynth.render."
                                  "_kernels) is not built or this CPU lacks AVX2/FMA")


@pytest.fixture(params=native.sampler_isas() or ["none"])
def each_isa(request, monkeypatch):
    """Runs a kernel test once per variant of the fused kernel this CPU has (AVX2, AVX-512)."""
    if request.param != "none":
        monkeypatch.setattr(native, "sampler_isa", {v: k for k, v in native.SAMPLER_ISAS.items()}[request.param])
    return request.param


@needs_kernel
@pytest.mark.parametrize("fill", ["extend", "smooth", "replicate", "constant"])
def test_fused_kernel_matches_opencv(scene, frontal, fill, each_isa):
    """The fused kernel and cv2.remap give the same views to within one grey level, on a
    tight crop whose views mostly sample outside the photo (the padded copy) and on the full
    photo, for the render and the aligned view; `reflect` (not a clamp) stays on OpenCV."""
    t_in, img, lm = input_view(scene, 25.0, 4.0)
    rng = np.random.default_rng(1)
    img = cv2.add(img, rng.integers(0, 40, img.shape, np.uint8))  # high frequencies: taps matter
    pt = prepared.prepare_table(frontal)
    for crop in (None, (90, 230)):
        photo, lm_c, K = img, lm, t_in.K.copy()
        if crop:
            photo, lm_c = img[crop[0]:crop[1], crop[0]:crop[1]].copy(), lm - crop[0]
            K[:2, 2] -= crop[0]
        cam = camera.estimate_camera(lm_c, frontal, K)
        views = {}
        for kernel in ("auto", "opencv"):
            src = source.prepare_source(photo, fill=fill, fill_value=(255, 0, 255))
            views[kernel] = (warp.render_view(src, cam.P, pt, kernel=kernel),
                             aligned.align_inplane(src, lm_c, 160, kernel=kernel)[0])
        for a, b in zip(views["auto"], views["opencv"]):
            d = np.abs(a.astype(int) - b)
            assert d.max() <= 1 and (d > 0).mean() < 0.05
    src = source.prepare_source(img, fill="reflect")
    assert not warp.uses_fused_sampler("auto", "cubic", src) and not warp.uses_fused_sampler(
        "auto", "linear", source.prepare_source(img))
    tiny = source.prepare_source(img[:3, :3].copy())  # a photo smaller than a cubic footprint: OpenCV
    assert not warp.uses_fused_sampler("auto", "cubic", tiny)
    assert warp.render_view(tiny, cam.P, pt).shape == (224, 224, 3)


@needs_kernel
@pytest.mark.parametrize("fill", ["extend", "smooth", "replicate"])
def test_fused_kernel_inside_the_photo_the_padded_copy_and_beyond(fill, each_isa):
    """Sample positions over the photo, its padded copy and far beyond both (clamped) give
    what cv2.remap gives on the padded copy with border replicate, to within one grey level."""
    rng = np.random.default_rng(3)
    photo = cv2.GaussianBlur(rng.integers(0, 256, (40, 52, 3), np.uint8), (3, 3), 0)
    src = source.prepare_source(photo, fill=fill, black_borders=False)
    ys, xs = np.mgrid[-70:110:0.73, -80:130:0.81].astype(np.float32)
    U = np.stack([xs, ys, np.ones_like(xs)])  # (3, h, w): with M = [I | 0] a point is its position
    M = np.hstack([np.eye(3), np.zeros((3, 1))])
    got = warp.sample_cubic(src, U, M)
    p = src.pad
    ref = cv2.remap(src.image, xs + p, ys + p, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    ref = np.clip(np.rint(ref), 0, 255).astype(np.uint8)
    d = np.abs(got.astype(int) - ref)
    assert d.max() <= 1 and (d > 0).mean() < 0.05


@needs_kernel
@pytest.mark.skipif(len(native.sampler_isas()) < 2, reason="this CPU runs one variant of the fused kernel only")
def test_fused_kernel_variants_are_bit_identical(scene, frontal, monkeypatch):
    t_in, img, lm = input_view(scene, 30.0, 5.0)
    img = cv2.add(img, np.random.default_rng(2).integers(0, 40, img.shape, np.uint8))
    pt = prepared.prepare_table(frontal)
    crop, K = img[80:240, 80:240].copy(), t_in.K.copy()
    K[:2, 2] -= 80
    cam = camera.estimate_camera(lm - 80, frontal, K)
    views = []
    for level in native.SAMPLER_ISAS:
        monkeypatch.setattr(native, "sampler_isa", level)
        views.append(warp.render_view(source.prepare_source(crop), cam.P, pt))
    assert np.array_equal(views[0], views[1])


@needs_kernel
def test_fused_kernel_builds_the_padded_copy_only_when_needed(scene, frontal):
    t_in, img, lm = input_view(scene, 0.0)
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm, frontal, t_in.K)
    src = source.prepare_source(img)
    warp.render_view(src, cam.P, pt)  # the whole 320 px photo: every sample inside it
    aligned.align_inplane(src, lm, 64, scale=2.0)
    assert not src.padded_built
    crop, K = img[90:230, 90:230].copy(), t_in.K.copy()
    K[:2, 2] -= 90
    src = source.prepare_source(crop)
    warp.render_view(src, camera.estimate_camera(lm - 90, frontal, K).P, pt)  # the planes leave the crop
    assert src.padded_built


@pytest.mark.parametrize("kernel", ["auto", "opencv"])
def test_resample_pixels_writes_those_pixels_only(kernel):
    """`warp.resample_pixels` (the fused kernel's scatter, or a sample and `put_pixels`) gives the
    chosen pixels of a view exactly what `sample_points` gives them, also where their footprints
    leave the photo (the padded copy, built on the way), and leaves every other pixel as it was."""
    if kernel == "auto" and not native.available("sampling"):
        pytest.skip("the fused kernel is not built here")
    rng = np.random.default_rng(5)
    photo = cv2.GaussianBlur(rng.integers(0, 256, (40, 52, 3), np.uint8), (3, 3), 0)
    src = source.prepare_source(photo, black_borders=False)
    view = rng.integers(0, 256, (30, 33, 3), np.uint8)
    idx = np.sort(rng.choice(view.shape[0] * view.shape[1], 301, replace=False)).astype(np.int64)
    pts = np.stack([rng.uniform(-20, 70, 301), rng.uniform(-20, 60, 301), np.ones(301)], 1).astype(np.float32)
    planar = np.ascontiguousarray(pts.T.reshape(3, 1, -1))
    M = np.hstack([np.eye(3), np.zeros((3, 1))])
    want = view.copy()
    sample = warp.sample_points(src, pts, planar, M, kernel=kernel)
    want.reshape(-1, 3)[idx] = sample
    got = view.copy()
    warp.resample_pixels(got, idx, src, pts, planar, M, kernel=kernel)
    assert np.array_equal(got, want)
    if kernel == "auto":
        assert src.padded_built  # the points beyond the photo resumed on the padded copy
    # blended: keep * pixel + take * sample (jaw_side's skin), to within one grey level
    keep = rng.uniform(0, 1, 301).astype(np.float32)
    take = (1 - keep) * rng.uniform(0.5, 1.0, 301).astype(np.float32)
    blended = view.copy()
    warp.resample_pixels(blended, idx, src, pts, planar, M, kernel=kernel, mix=np.stack([keep, take]))
    ref = view.reshape(-1, 3)[idx] * keep[:, None] + sample.astype(np.float32) * take[:, None]
    d = np.abs(blended.reshape(-1, 3)[idx].astype(np.float32) - ref)
    assert d.max() <= 1.0 and np.array_equal(np.delete(blended.reshape(-1, 3), idx, 0),
                                              np.delete(view.reshape(-1, 3), idx, 0))
    with pytest.raises(ValueError, match="C-contiguous"):  # a strided view would be written to a copy
        warp.resample_pixels(np.zeros((30, 66, 3), np.uint8)[:, ::2], idx, src, pts, planar, M, kernel=kernel)


@needs_kernel
def test_fused_kernel_scatter_refuses_pixels_outside_the_view():
    from facesynth.render import _kernels as _warp

    U = np.full((3, 4), 3.0, np.float32)
    base = np.zeros((8, 8, 4), np.uint8)
    out = np.zeros((5, 3), np.uint8)
    assert _warp.cubic(U, np.eye(3, 4), base, 8, 8, None, 0, 0, 0, 0, out, 0, np.array([4, 0, 2, 1])) == 4
    for bad in ([0, 1, 2, 5], [0, -1, 2, 3]):
        with pytest.raises(IndexError, match="outside out's 5 pixels"):
            _warp.cubic(U, np.eye(3, 4), base, 8, 8, None, 0, 0, 0, 0, out, 0, np.array(bad, np.int64))
    with pytest.raises(ValueError, match="sizes"):  # one index a point
        _warp.cubic(U, np.eye(3, 4), base, 8, 8, None, 0, 0, 0, 0, out, 0, np.array([0, 1, 2], np.int64))
    with pytest.raises(ValueError, match="sizes"):  # a (keep, take) pair a point
        _warp.cubic(U, np.eye(3, 4), base, 8, 8, None, 0, 0, 0, 0, out, 0, np.array([4, 0, 2, 1]),
                    np.ones((2, 3), np.float32))


def test_take_and_put_pixels_are_fancy_indexing():
    from facesynth.render.pixels import put_pixels, take_pixels

    rng = np.random.default_rng(6)
    view = rng.integers(0, 256, (20, 17, 3), np.uint8)
    idx = rng.choice(20 * 17, 50, replace=False)
    assert np.array_equal(take_pixels(view, idx), view.reshape(-1, 3)[idx])
    values = rng.integers(0, 256, (50, 3), np.uint8)
    want = view.copy()
    want.reshape(-1, 3)[idx] = values
    put_pixels(view.reshape(-1, 3), idx, values)  # (H * W, 3) or (H, W, 3): the same pixels
    assert np.array_equal(view, want)
    with pytest.raises(ValueError, match="C-contiguous uint8"):
        take_pixels(view[:, ::2], idx)


@needs_kernel
def test_fused_kernel_refuses_mismatched_buffers():
    from facesynth.render import _kernels as _warp

    U = np.zeros((10, 3), np.float32)
    M = np.eye(3, 4)
    base = np.zeros((8, 8, 4), np.uint8)
    with pytest.raises(ValueError, match="sizes"):
        _warp.cubic(U, M, base, 8, 8, None, 0, 0, 0, 0, np.zeros((9, 3), np.uint8))
    with pytest.raises(ValueError, match="sizes"):
        _warp.cubic(U, M, base, 9, 8, None, 0, 0, 0, 0, np.zeros((10, 3), np.uint8))
    out = np.zeros((10, 3), np.uint8)
    assert _warp.cubic(U, M, base, 8, 8, None, 0, 0, 0, 0, out) == 0  # (0, 0) needs the padding
    assert _warp.cubic(U, M, base, 8, 8, base, 8, 8, 0, 0, out) == 10
    with pytest.raises(ValueError, match="isa 9 is not available"):
        _warp.cubic(U, M, base, 8, 8, base, 8, 8, 0, 0, out, 9)


def test_one_kernel_switch(scene, frontal):
    """Every function with a C path takes kernel='auto'|'opencv' and nothing else; native.use
    is the one decision, native.available the one build predicate."""
    t_in, img, lm = input_view(scene, 10.0)
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm, frontal, t_in.K)
    src = source.prepare_source(img)
    for call in (lambda: warp.render_view(src, cam.P, pt, kernel="native"),
                 lambda: source.prepare_source(img, kernel="fast"),
                 lambda: camera.estimate_camera(lm, frontal, t_in.K, kernel="c"),
                 lambda: native.use("auto", "everything")):
        with pytest.raises(ValueError):
            call()
    for part in native.PARTS:
        assert native.use("opencv", part) is False
        assert native.use("auto", part) == native.available(part)


def test_projection_gives_the_table_its_own_pixels(frontal):
    """With the table's own camera as the input camera the maps are the identity."""
    pt = prepared.prepare_table(frontal, contexts=("head+background",))
    w = pt.warps["head+background"]
    M = (frontal.K @ np.hstack([frontal.R, frontal.t.reshape(3, 1)])).astype(np.float32)
    maps = warp.project_table(w, M)
    y0, y1, x0, x1 = w.box
    yy, xx = np.mgrid[y0:y1, x0:x1]
    ok = np.isfinite(frontal.U[y0:y1, x0:x1]).all(2)
    assert np.abs(maps[..., 0][ok] - xx[ok]).max() < 0.05
    assert np.abs(maps[..., 1][ok] - yy[ok]).max() < 0.05
    assert maps.shape == (y1 - y0, x1 - x0, 2) and maps.dtype == np.float32


def test_face_context_is_the_face_on_a_constant_background(scene, frontal):
    t_in, img, lm = input_view(scene, 10.0)
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm, frontal, t_in.K)
    out = warp.render_view(source.prepare_source(img), cam.P, pt, "face", background=(7, 200, 33))
    face = frontal.region == REGION_FACE
    assert (out[~face] == (7, 200, 33)).all()
    assert not (out[face] == (7, 200, 33)).all(1).any()


@pytest.mark.parametrize("fill", ["extend", "smooth", "reflect", "replicate"])
def test_points_outside_the_photo_get_no_holes(scene, frontal, fill):
    """A tight crop of the photo: most background points project outside it; no pixel of the
    render is left at a constant hole colour."""
    t_in, img, lm = input_view(scene, 0.0)
    crop = img[90:230, 90:230].copy()  # the face only
    lm_c = lm - 90
    K = t_in.K.copy()
    K[0, 2] -= 90
    K[1, 2] -= 90
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm_c, frontal, K)
    out = warp.render_view(source.prepare_source(crop, fill=fill), cam.P, pt)
    q = cam.project(np.nan_to_num(frontal.U.reshape(-1, 3))).reshape(224, 224, 2)
    outside = ~((q[..., 0] > 0) & (q[..., 0] < 139) & (q[..., 1] > 0) & (q[..., 1] < 139))
    assert outside.mean() > 0.3
    const = warp.render_view(source.prepare_source(crop, fill="constant", fill_value=(255, 0, 255)), cam.P, pt)
    assert (const[outside] == (255, 0, 255)).all(1).mean() > 0.9  # the debugging fill shows the holes
    assert not (out[outside] == (255, 0, 255)).all(1).any()
    assert (out[outside].max(1) > 20).mean() > 0.99  # no black holes either


@pytest.mark.parametrize("fill", ["extend", "smooth"])
def test_padded_fills_have_no_streaks(fill):
    """Far outside the photo `extend` and `smooth` are a blurred colour field: its gradient is
    small, unlike the replicate border's stripes."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (100, 100, 3), dtype=np.uint8)
    s = source.prepare_source(img, "linear", fill, pad=0.5)
    band = s.image[:, :20].astype(np.float32)  # left edge of the pad, 30+ px outside the photo
    assert np.abs(np.diff(band, axis=0)).mean() < 3.0
    r = source.prepare_source(img, "linear", "replicate")
    assert np.abs(np.diff(r.image[:, :2].astype(np.float32), axis=0)).mean() > 30.0
    inside = s.image[s.pad:s.pad + 100, s.pad:s.pad + 100]
    assert np.array_equal(inside, img)  # the photo itself is untouched


@pytest.mark.parametrize("n, sp", [(31, 8), (5, 8), (47, 3), (2, 1), (500, 125)])
def test_extend_far_field_spread_is_the_gaussian_blurs(n, sp):
    """`extend`'s far field smooths each border line with Gaussians of sigma SPREAD 2^i (a
    replicated border), mixed log-linearly by the distance; `_spread`'s one product with its
    weights gives those blurs to float rounding, also for lines shorter than a kernel, and a
    large photo's small copy (500 samples, whose matrix would take 125 MB) takes the blurs."""
    rng = np.random.default_rng(n)
    lines = rng.integers(0, 256, (2, n, 3)).astype(np.uint8)
    rows = np.float32(lines)
    lo, hi, t = source._spread_taps(sp)
    lev = np.stack([cv2.GaussianBlur(rows, (2 * min(int(3 * source.SPREAD * 2 ** i), n - 1) + 1, 1),
                                     sigmaX=source.SPREAD * 2 ** i, sigmaY=0, borderType=cv2.BORDER_REPLICATE)
                    for i in range(int(hi[-1]) + 1)])
    want = lev[lo] * (1 - t) + lev[hi] * t
    source._spread_weights.cache_clear()
    got = source._spread(lines, sp)
    assert got.shape == (sp, 2, n, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=2e-3)
    # a matrix only where it is small (a large photo's would grow as sp n^2)
    assert source._spread_weights.cache_info().currsize == int(sp * n * n <= source.SPREAD_MATRIX_MAX)


@pytest.mark.parametrize("kernel", ["auto", "opencv"])
def test_extend_fill_never_mirrors_what_the_frame_cuts(scene, frontal, kernel):
    """A tight crop whose right border has, on flat grey, a white blob touching the border and
    a white bar 4-6 px inside it. A view sampling beyond that border shows neither a second blob
    nor a second bar where the mirror would put them (the old `smooth` fill does: checked, so
    the test can fail), and 20-30 px out the blob has faded to under a third of its contrast
    (the far field is the border's colour over a stretch that grows with the distance)."""
    t_in, img, lm = input_view(scene, 0.0)
    crop = img[90:230, 90:230].copy()
    n = crop.shape[1]
    crop[:, n - 30:] = 128
    yy, xx = np.mgrid[:140, :140]
    crop[(yy - 40) ** 2 + (xx - (n - 1 - 6)) ** 2 <= 36] = 255  # blob: centre 6 px in, radius 6
    crop[70:100, n - 7:n - 4] = 255                            # bar: 4-6 px inside the border
    K = t_in.K.copy()
    K[:2, 2] -= 90
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm - 90, frontal, K)
    q = cam.project(np.nan_to_num(frontal.U.reshape(-1, 3))).reshape(224, 224, 2)
    d, y = q[..., 0] - (n - 1), q[..., 1]  # px beyond the right border; row
    grey = lambda v: v.astype(np.float32).mean(-1)  # noqa: E731
    views = {f: grey(warp.render_view(source.prepare_source(crop, fill=f), cam.P, pt, kernel=kernel))
             for f in ("extend", "smooth")}
    mirror_blob = (np.hypot(d - 6, y - 40) <= 3) & np.isfinite(frontal.U).all(-1)
    mirror_bar = (d >= 4.5) & (d <= 5.5) & (y > 75) & (y < 95)
    far_blob = (d >= 20) & (d <= 30) & (np.abs(y - 40) <= 3)
    for m in (mirror_blob, mirror_bar, far_blob):
        assert m.sum() >= 3
    assert views["smooth"][mirror_bar].mean() > 128 + 0.5 * 127   # the mirror draws the bar again
    assert views["smooth"][mirror_blob].mean() > 128 + 0.4 * 127  # and the blob
    assert views["extend"][mirror_bar].mean() < 128 + 0.1 * 127
    assert views["extend"][mirror_blob].mean() < 128 + 0.2 * 127
    assert views["extend"][far_blob].mean() < 128 + 0.3 * 127


def test_black_border_wedges_are_filled():
    img = np.full((120, 120, 3), 180, np.uint8)
    img[:30, :30][np.tri(30, dtype=bool)[::-1]] = 0  # a black wedge in a corner (LFW deep-funneled)
    img[60:64, 60:64] = 0  # a dark spot inside the photo is content, not border
    mask = source.black_border_mask(img)
    assert mask is not None and mask[0, 0] and not mask[62, 62] and not mask[100, 100]
    filled = source.fill_masked(img, mask)
    assert filled[2, 2].min() > 150 and (filled[62, 62] == 0).all()
    assert source.black_border_mask(np.full((50, 50, 3), 100, np.uint8)) is None


def _antialiased_wedge(h: int = 120, w: int = 120, level: int = 200) -> np.ndarray:
    """A grey photo with two funnelling wedges drawn with their edges antialiased (16x16
    supersampled coverage): x > 100 + 0.35 (y - 60) on the right (blend pixels between black and
    the photo along the edge) and a sliver along the left border, x < 0.06 (y - 70) - 0.5, whose
    tip runs out along the border (a column of half-dark pixels there)."""
    ss = 16
    yy, xx = np.mgrid[:h * ss, :w * ss]
    x, y = (xx + 0.5) / ss - 0.5, (yy + 0.5) / ss - 0.5
    inside = (x > 100 + 0.35 * (y - 60)) | (x < 0.06 * (y - 70) - 0.5)
    cover = inside.reshape(h, ss, w, ss).mean((1, 3))
    img = np.full((h, w, 3), level, np.float64) * (1 - cover)[..., None]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_a_wedges_antialiased_edge_and_tip_are_filled_too():
    """The warp's blend of black and photo along a wedge's edge (inside the real pixels' hull) and
    at its tip on the border would stay a dark line beside the fill, which the views' background
    and the out-of-image fill carry on as dark strokes: the fill takes them too."""
    img = _antialiased_wedge()
    edge = (img.max(2) > 20) & (img.max(2) < 130)  # blends darker than 0.65 of the photo
    assert edge.sum() > 60  # are there
    for kernel in ("opencv", "auto"):
        mask = source.black_border_mask(img, kernel=kernel)
        assert mask is not None and mask[edge].all(), kernel
        filled = source.fill_masked(img, mask, kernel=kernel)
        assert filled.max(2).min() >= 130, kernel  # no dark pixel left anywhere
        yy, xx = np.mgrid[:120, :120]
        photo = (xx < 100 + 0.35 * (yy - 60) - 4) & (yy >= 4) & (xx >= 7)  # beyond the blends and the tips
        assert not mask[photo].any(), kernel  # stays the photo's own


def test_dark_content_at_the_border_is_not_a_wedge():
    """Dark hair or clothes touching the border beside a wedge stay the photo's own: only what
    lies outside the convex region of the photo's pixels is filled (a brown smudge otherwise)."""
    h = w = 160
    img = np.full((h, w, 3), 170, np.uint8)
    yy, xx = np.mgrid[:h, :w]
    img[yy > 148 - 0.06 * xx] = 0  # the aligning warp's wedge along the bottom border (a straight edge)
    img[(yy - 159) ** 2 + (xx - 80) ** 2 < 35 ** 2] = 5  # dark hair/suit reaching into it from the photo
    for kernel in ("opencv", "auto"):
        mask = source.black_border_mask(img, kernel=kernel)
        assert mask is not None and mask[159, 5] and mask[159, 155], kernel  # the wedge
        assert not mask[130, 80] and not mask[140, 60], kernel  # the hair
    assert source.outside_photo_frame(None) is None


needs_prep = pytest.mark.skipif(not native.available("prep"), reason="facesynth.render._kernels is not built")


def wedged_photos(n: int = 60, seed: int = 0) -> list[np.ndarray]:
    """Noisy photos of many sizes (odd, tiny) with what funnelled datasets carry: black
    wedges at the border with JPEG-noisy edges, dark seams along it, dark content inside."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        h, w = (int(v) for v in rng.integers(1, 90, 2)) if i % 4 else (int(v) for v in rng.integers(60, 260, 2))
        img = rng.integers(30, 256, (h, w, 3)).astype(np.uint8)
        yy, xx = np.mgrid[:h, :w]
        for _ in range(int(rng.integers(0, 4))):  # wedges: half-planes through a border point
            a, c = rng.normal(size=2)
            wedge = a * (xx - rng.integers(0, w)) + c * (yy - rng.integers(0, h)) > abs(a * w + c * h) * 0.3
            img[wedge] = rng.integers(0, 12, (int(wedge.sum()), 3))
        img[rng.random((h, w)) < 0.05] = rng.integers(0, 40, 3)  # dark specks, seams, noise
        if h > 10 and w > 10:
            img[h // 2 - 3:h // 2 + 3, w // 2 - 3:w // 2 + 3] = 0  # dark content inside
        out.append(img)
    return out


@needs_prep
def test_native_black_border_mask_is_the_opencv_one():
    """The C pass gives the numpy/OpenCV mask bit for bit, for every parameter setting,
    on odd and tiny sizes; and None exactly when that does."""
    found = 0
    for i, img in enumerate(wedged_photos()):
        for threshold, grow, weak, reach in ((10, 2, 28, 3), (20, 0, 20, 0), (5, 4, 60, 1)):
            a = source.black_border_mask(img, threshold, grow, weak, reach, kernel="opencv")
            b = source.black_border_mask(img, threshold, grow, weak, reach, kernel="auto")
            assert (a is None) == (b is None), (i, img.shape, threshold)
            if a is not None:
                found += 1
                assert b.dtype == np.uint8 and np.array_equal(a, b), (i, img.shape, threshold)
    assert found > 60  # most photos do have wedges


@needs_prep
def test_native_black_border_mask_on_lfw(lfw_dir):
    paths = sorted(lfw_dir.rglob("*.jpg"))[:200]
    masks = 0
    for p in paths:
        img = cv2.imread(str(p))
        a, b = source.black_border_mask(img, kernel="opencv"), source.black_border_mask(img, kernel="auto")
        assert (a is None) == (b is None) and (a is None or np.array_equal(a, b)), p.name
        masks += a is not None
    assert masks > 0.8 * len(paths)  # deep-funneled LFW: most images carry wedges


@needs_prep
def test_native_block_mean_is_opencvs_area_shrink():
    rng = np.random.default_rng(3)
    for i in range(80):
        k = int(rng.integers(3, 10)) if i % 4 else source.SHRINK
        h, w = (int(v) for v in rng.integers(k, 200, 2))
        img = rng.integers(0, 256, (h, w, 3) if i % 2 else (h, w), dtype=np.uint8)
        assert np.array_equal(source._shrink(img, k, kernel="auto"), source._shrink(img, k, kernel="opencv")), (h, w, k)
    img = rng.integers(0, 256, (50, 50, 3), dtype=np.uint8)  # k = 2 and tiny stay on OpenCV
    assert np.array_equal(source._shrink(img, 2, kernel="auto"), source._shrink(img, 2, kernel="opencv"))
    assert source._shrink(img[:5, :5], 8, kernel="auto").shape == (1, 1, 3)


def _native_and_opencv_pads(img: np.ndarray, pad: float, fade: float, fill: str):
    """(native padded BGR, OpenCV padded BGR, pad px, the photo with its wedges filled)."""
    a = source.prepare_source(img, "cubic", fill, pad, fade, kernel="auto")
    b = source.prepare_source(img, "cubic", fill, pad, fade, kernel="opencv")
    assert np.array_equal(a.photo, b.photo)
    assert a.image4.shape == b.image4.shape and a.pad == b.pad
    return a.image4[..., :3], b.image4[..., :3], a.pad, a.photo


@needs_prep
@pytest.mark.parametrize("fill", source.PADDED_FILLS)
@pytest.mark.parametrize("pad,fade", [(0.25, 0.1), (0.5, 0.3), (0.05, 0.05)])
def test_native_smooth_pad_matches_opencv(pad, fade, fill):
    """The C pad (extend and smooth) is the OpenCV one to within one grey level (OpenCV's
    bilinear upscale of the far field is fixed-point), and the photo itself is copied exactly;
    tiny photos whose fade band is wider than they are included."""
    for img in wedged_photos(40, seed=1):
        h, w = img.shape[:2]
        a, b, p, photo = _native_and_opencv_pads(img, pad, fade, fill)
        d = np.abs(a.astype(int) - b)
        assert d.max() <= 1 and (d > 0).mean() < 0.03, (img.shape, d.max(), (d > 0).mean())
        assert np.array_equal(a[p:p + h, p:p + w], photo)


@needs_prep
@pytest.mark.parametrize("fill", source.PADDED_FILLS)
def test_native_smooth_pad_on_lfw(lfw_dir, fill):
    for path in sorted(lfw_dir.rglob("*.jpg"))[:60]:
        a, b, _, _ = _native_and_opencv_pads(cv2.imread(str(path)), 0.25, 0.1, fill)
        d = np.abs(a.astype(int) - b)
        assert d.max() <= 1 and (d > 0).mean() < 0.02, path.name


def test_soft_symmetry_never_touches_the_eyes(scene, frontal):
    t_in, img, lm = input_view(scene, 35.0)
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm, frontal, t_in.K)
    src = source.prepare_source(img)
    plain = warp.render_view(src, cam.P, pt)
    sym = warp.render_view(src, cam.P, pt, symmetry=symmetry.SymmetryParams(), cam_center=cam.center)
    eye = frontal.eye_mask
    assert eye.sum() > 100
    assert np.array_equal(sym[eye], plain[eye])
    changed = (sym != plain).any(2)
    assert changed.sum() > 500  # the far side of the face did take its mirror's colour
    far_side = np.zeros_like(eye)
    far_side[:, 112:] = True  # yaw > 0 hides the subject's left: the image's right in a frontal view
    assert changed[far_side].sum() > 5 * changed[~far_side].sum()
    # on a frontal photo nothing is hidden: (almost) nothing changes
    t0, img0, lm0 = input_view(scene, 0.0)
    cam0 = camera.estimate_camera(lm0, frontal, t0.K)
    src0 = source.prepare_source(img0)
    a = warp.render_view(src0, cam0.P, pt)
    b = warp.render_view(src0, cam0.P, pt, symmetry=symmetry.SymmetryParams(), cam_center=cam0.center)
    assert (a != b).any(2).mean() < 0.01


def test_soft_symmetry_box_equals_the_full_frame_blend(scene, frontal):
    """soft_symmetry blends only the box around the weighted pixels: the result is the
    full-frame blend (upsample, blur, keep map, mirror, blend) computed the plain way."""
    t_in, img, lm = input_view(scene, 35.0)
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm, frontal, t_in.K)
    view = warp.render_view(source.prepare_source(img), cam.P, pt)
    sym, params = pt.symmetry, symmetry.SymmetryParams()
    w = symmetry.symmetry_weights(sym, cam.center, params, cam.P)
    small = np.zeros(sym.small[0] * sym.small[1], np.float32)
    small[sym.idx] = np.where(w > 1.0 / 512, w, 0)
    H, W = view.shape[:2]
    wmap = cv2.GaussianBlur(cv2.resize(small.reshape(sym.small), (W, H), interpolation=cv2.INTER_LINEAR), (5, 5), 1.2)
    wmap *= sym.keep_map
    mirrored = cv2.remap(view, sym.mirror_xy, None, cv2.INTER_NEAREST)
    expected = cv2.blendLinear(view, mirrored, 1.0 - wmap, wmap)
    got = symmetry.soft_symmetry(view.copy(), cam.center, sym, params, M=cam.P)
    assert (got != view).any()
    np.testing.assert_array_equal(got, expected)


@pytest.mark.skipif(not native.available("symmetry"), reason="facesynth.render._kernels is not built")
@pytest.mark.parametrize("yaw", [20.0, 35.0, -30.0])
def test_native_soft_symmetry_matches_numpy_and_opencv(scene, frontal, yaw):
    """The C passes (weights, the occluders' depth splat, mirror blend) give the numpy weights
    to float rounding and the OpenCV-blended view to within one grey level, on every weighted
    pixel and nowhere else."""
    t_in, img, lm = input_view(scene, yaw)
    pt = prepared.prepare_table(frontal)
    cam = camera.estimate_camera(lm, frontal, t_in.K)
    view = warp.render_view(source.prepare_source(img), cam.P, pt)
    sym = pt.symmetry
    for params in (symmetry.SymmetryParams(), symmetry.SymmetryParams(occlusion=False)):
        a = symmetry.symmetry_weights(sym, cam.center, params, cam.P, kernel="auto")
        b = symmetry.symmetry_weights(sym, cam.center, params, cam.P, kernel="opencv")
        np.testing.assert_allclose(a, b, atol=2e-5)
        assert (b > 0.01).sum() > 50  # the test sees weighted pixels
        for face_only in (False, True):
            got = symmetry.soft_symmetry(view.copy(), cam.center, sym, params, face_only, cam.P, kernel="auto")
            ref = symmetry.soft_symmetry(view.copy(), cam.center, sym, params, face_only, cam.P, kernel="opencv")
            d = np.abs(got.astype(int) - ref)
            assert d.max() <= 1 and (d > 0).mean() < 0.001
            assert (got != view).any()
            assert np.array_equal(got[frontal.eye_mask], view[frontal.eye_mask])


def test_symmetry_mirror_pixels(frontal):
    """The mirror pixel of a frontal view is (about) the horizontally mirrored pixel."""
    s = prepared.prepare_table(frontal).symmetry
    W = frontal.size[1]
    ok = s.keep_map > 0
    yy, xx = np.nonzero(ok)
    assert np.median(np.abs(s.mirror_xy[yy, xx, 0] - (W - 1 - xx))) <= 1
    assert np.median(np.abs(s.mirror_xy[yy, xx, 1] - yy)) <= 1
    assert (s.keep_map[frontal.eye_mask] == 0).all() and (s.keep_map_face[frontal.region != REGION_FACE] == 0).all()


def test_flip_input_mirrors_image_and_landmarks(scene):
    t_in, img, lm = input_view(scene, 30.0)
    f_img, f_lm = source.flip_input(img, lm)
    assert np.array_equal(f_img, img[:, ::-1])
    assert np.allclose(f_lm, ibug.flip_landmarks(lm, IN_SIZE))
    c = camera.estimate_camera(lm, scene.landmarks3d, t_in.K)
    cf = camera.estimate_camera(f_lm, scene.landmarks3d, t_in.K)
    assert abs(c.yaw + cf.yaw) < 2.0  # the mirrored photo shows the other side
    assert source.should_flip(-20.0, +1) and not source.should_flip(20.0, +1) and not source.should_flip(-20.0, 0)


def test_choose_pitch_keeps_the_photos_tilt_or_levels_it():
    poses = [(0.0, 0.0, 0.0), (0.0, -10.0, 0.0), (0.0, 10.0, 0.0), (40.0, 0.0, 0.0), (40.0, -10.0, 0.0)]
    assert targets.choose_pitch(poses, -12.0) == [(0.0, -10.0, 0.0), (40.0, -10.0, 0.0)]
    assert targets.choose_pitch(poses, 7.0) == [(0.0, 10.0, 0.0), (40.0, 0.0, 0.0)]
    assert targets.choose_pitch(poses, -5.0) == [(0.0, 0.0, 0.0), (40.0, 0.0, 0.0)]  # a tie: the smaller tilt
    assert targets.choose_pitch(poses, -12.0, "level") == [(0.0, 0.0, 0.0), (40.0, 0.0, 0.0)]
    assert targets.choose_pitch(poses, -12.0, "all") == poses
    only = [(55.0, 0.0, 0.0)]  # tables baked level only: every photo gets them
    assert targets.choose_pitch(only, -18.0) == only


def test_fixed_targets_bare_yaws_take_every_baked_pitch_exact_poses_one():
    avail = [(0.0, -10.0, 0.0), (0.0, 0.0, 0.0), (40.0, 0.0, 0.0), (40.0, 0.0, 10.0)]
    assert targets.parse_targets([0, [40, 0, 10]], avail) == [((0.0, -10.0, 0.0), False), ((0.0, 0.0, 0.0), False),
                                                              ((40.0, 0.0, 10.0), True)]
    with pytest.raises(ConfigError, match="not among the baked"):
        targets.parse_targets([[0, 10]], avail)


def test_near_view_targets():
    avail = [0, 22, 40, 55, 75]
    assert targets.near_view_targets(5, avail) == [0, 22, 40, 55, 75]
    assert targets.near_view_targets(20, avail) == [40, 55, 75]
    assert targets.near_view_targets(40, avail) == [55, 75]
    assert targets.near_view_targets(80, avail) == [55, 75]
    rules = [{"max_yaw": 30, "yaws": [0, 22]}, {"max_yaw": 90, "yaws": "all"}]
    assert targets.near_view_targets(10, avail, rules) == [0, 22]
    assert targets.near_view_targets(10, [0, 40], rules) == [0]  # unbaked poses are left out


def test_align_inplane_puts_landmarks_on_the_reference(scene):
    t_in, img, lm = input_view(scene, 0.0, 0.0, 20.0)  # rolled 20 deg in the image
    src = source.prepare_source(img)
    out, A = aligned.align_inplane(src, lm, size=160)
    assert out.shape == (160, 160, 3) and out.dtype == np.uint8
    ref = aligned.reference_points(160)
    moved = lm[ibug.INNER_FACE] @ A[:, :2].T + A[:, 2]
    ok = np.isfinite(scene.landmarks3d[ibug.INNER_FACE]).all(1)
    assert np.median(np.linalg.norm(moved[ok] - ref[ibug.INNER_FACE][ok], axis=1)) < 6.0
    # roll > 0 turns the head counter-clockwise on screen; undoing it is +20 deg in y-down pixels
    assert abs(np.degrees(np.arctan2(A[1, 0], A[0, 0])) - 20) < 3
    # the transform is applied to the real image: the mapped eye centre has the eye's colour
    eye = lm[ibug.RIGHT_EYE].mean(0)
    e = eye @ A[:, :2].T + A[:, 2]
    assert np.abs(out[int(round(e[1])), int(round(e[0]))].astype(int)
                  - img[int(round(eye[1])), int(round(eye[0]))].astype(int)).max() < 25


def test_similarity_transform_is_exact_on_a_similarity():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(30, 2)) * 50
    a = np.radians(17)
    A = 1.3 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Q = P @ A.T + [5.0, -7.0]
    T = aligned.similarity_transform(P, Q)
    assert np.allclose(T[:, :2], A) and np.allclose(T[:, 2], [5.0, -7.0])


def test_finish_view_and_contact_sheet():
    img = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    assert warp.finish_view(img).shape == (224, 224, 3)
    assert warp.finish_view(img, 160).shape == (160, 160, 3)
    c = warp.finish_view(img, None, crop=0.5)
    assert c.shape == (112, 112, 3) and np.array_equal(c, img[56:168, 56:168])
    sheet = stage.contact_sheet([[img, img[:100]], [img]], [["a", "b"], ["c"]], cell=64)
    assert sheet.dtype == np.uint8 and sheet.shape[0] > 2 * 64


def _plain_and_destreaked(scene, yaw: float, params):
    """(table, prepared table, input camera, view without destreak, view with `params`) of a
    frontal photo of the textured synthetic head rendered to `yaw`."""
    from facesynth.bake import bake_view

    table = bake_view(scene, yaw)
    pt = prepared.prepare_table(table, contexts=("head+background",), symmetry=False, grazing=True)
    t_in, img, lm = input_view(scene, 0.0)
    cam = camera.estimate_camera(lm, table, t_in.K)
    src = source.prepare_source(img)
    plain = warp.render_view(src, cam.P, pt)
    return table, pt, cam, plain, warp.render_view(src, cam.P, pt, cam_center=cam.center, destreak_params=params)


def test_destreak_smooths_grazing_background_and_keeps_the_face(scene):
    """Frontal photo -> profile view: the side of the head and the side plane come from thin
    strips of the photo; destreak smooths them and never touches face pixels."""
    t75, _, _, plain, smooth = _plain_and_destreaked(scene, 75.0, destreak.DestreakParams())
    face = t75.region == REGION_FACE
    assert np.array_equal(plain[face], smooth[face])
    changed = (plain != smooth).any(2) & ~face
    assert changed.mean() > 0.05
    # stripes are gone where it changed: less high-frequency energy there
    lap = lambda im: np.abs(cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), cv2.CV_32F))
    assert lap(smooth)[changed].mean() < 0.7 * lap(plain)[changed].mean()


def test_face_stretch_blur_smooths_only_the_face_the_view_stretches(scene):
    """Frontal photo -> 55-degree view: the cheek towards the ear is stretched from a thin strip of
    the photo (streaks); `face_stretch` smooths the face pixels the view shows more than 1.5x
    wider than the photo does, where the stretch is large, and leaves the face the photo sees
    about as well as the view (stretch under 1.2) untouched."""
    t55, pt, cam, plain, smooth = _plain_and_destreaked(scene, 55.0,
                                                        destreak.DestreakParams(context=False, face_stretch=1.5))
    g = pt.grazing
    cos = destreak.facing(g, cam.center.astype(np.float32))
    stretch = np.full(g.small[0] * g.small[1], np.nan, np.float32)
    face_samples = g.idx[g.face_idx]
    stretch[face_samples] = g.view_cos[g.face_idx] / np.maximum(cos[g.face_idx], 1e-3)
    stretch = cv2.resize(stretch.reshape(g.small), t55.size[::-1], interpolation=cv2.INTER_NEAREST)
    face = t55.region == REGION_FACE
    changed = (plain != smooth).any(2)
    assert np.array_equal(plain[~face & (cv2.dilate(face.astype(np.uint8), np.ones((9, 9))) == 0)],
                          smooth[~face & (cv2.dilate(face.astype(np.uint8), np.ones((9, 9))) == 0)])
    low = face & (stretch < 1.2) & (cv2.dilate((stretch > 1.4).astype(np.uint8), np.ones((9, 9))) == 0)
    assert low.sum() > 500 and not changed[low].any()  # the face the photo sees well
    high = face & (stretch > 3.0)
    assert high.sum() > 100 and changed[high].mean() > 0.9
    lap = lambda im: np.abs(cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), cv2.CV_32F))
    assert lap(smooth)[high].mean() < 0.7 * lap(plain)[high].mean()
