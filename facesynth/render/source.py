"""The input side of the render: an input photo prepared once for every view to sample it.

`prepare_source` fills the near-black wedges aligned datasets leave at the border
(`black_border_mask`, `fill_masked`) and returns a `Source`, which builds on first use the
copies the samplers read and, only when a view samples outside the photo, the padded copy for
the out-of-image fill (``fill``):

- ``extend`` (default): nothing is mirrored. The photo's border is carried outward, smoothed
  along the border more the farther out (on the photo's 1/8 copy, then blurred: the far
  field), with the photo's own border pixels fading into it over ``fade`` of the image size
  (continuous colour at the border). A face, nose or collar that the frame cuts is never shown
  a second time; the background beside it is carried out, and the cut feature fades into it.
- ``smooth``: the image mirrored across its border (OpenCV reflect-101) fading, over ``fade``,
  into a heavily blurred copy of that mirror. No holes and no streaks, but where the frame cuts
  the face or head (tight crops, profiles) the mirror shows it twice (a second nose beside a
  profile's, a mirrored chin or collar below the chin).
- ``reflect``: the plain mirror (sharp, may duplicate features near tight crops).
- ``replicate``: OpenCV border replicate (the paper's behaviour: streaks).
- ``constant``: a constant ``fill_value`` (visible holes; for debugging / masks).

`flip_input` / `should_flip`: the photo mirrored to the side the tables were baked for.
`reduce_photo`: a photo that shows the face larger than the views do, reduced once before any
view samples it (``max_input_scale``).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from .. import ibug
from ..imageio import DecodedImage
from . import native

FILLS = ("extend", "smooth", "reflect", "replicate", "constant")
PADDED_FILLS = ("extend", "smooth")  # a far field fading in over `fade` (`_pad_image`)
SHRINK = 8  # the factor of the small copies the fills are computed on
FAR_SIGMA = 1.5  # px of the small copy: the blur of the far field


class Source:
    """An input image ready to be sampled by every view.

    Everything is built on first use: the sampling copies for OpenCV (`base`, `image`) or for
    the fused kernel (`base4`, `image4`), and the padded copy for the out-of-image fill only
    when a view or the aligned view samples outside the photo (on centred crops such as LFW
    many views do not).

    Attributes:
        photo: uint8 (H, W, 3) BGR, the photo with its black-border wedges filled.
        width, height: its size.
        base: (H, W, 3) the photo in OpenCV's sampling dtype: float32 for cubic, uint8 for
            linear (what cv2.remap is fastest with for that interpolation).
        image, pad, border, border_value: the (H + 2 pad, W + 2 pad, 3) padded copy in that
            dtype, the pad width, and the cv2 border mode (and colour) beyond it.
        base4, image4: uint8 BGRA copies of the photo and the padded copy (the fused kernel's
            input: one 16-byte load per footprint row).

    far: px beyond the frame within which the out-of-image fill still carries the frame's own
        pixels (extend / smooth: their fade band; 0 for the other fills).

    `build_padded(source)` returns (uint8 padded copy, BGR or BGRA; pad; border; colour).
    """

    def __init__(self, photo: np.ndarray, build_padded, interpolation: str = "cubic", fill: str = "extend"):
        self.photo = photo
        self.far = 0.0  # px beyond the frame within which the fill still carries the frame's pixels
        self.height, self.width = photo.shape[:2]
        self.interpolation = interpolation
        self.fill = fill
        self._build = build_padded
        self._padded = None
        self._cache: dict[str, np.ndarray] = {}

    def _get(self) -> tuple:
        if self._padded is None:
            self._padded = self._build(self)
        return self._padded

    def _cached(self, name: str, make) -> np.ndarray:
        a = self._cache.get(name)
        if a is None:
            a = self._cache[name] = make()
        return a

    @property
    def base(self) -> np.ndarray:
        return self._cached("base", lambda: _sampling(self.photo, self.interpolation))

    @property
    def image(self) -> np.ndarray:
        return self._cached("image", lambda: _sampling(_channels(self._get()[0], 3), self.interpolation))

    @property
    def base4(self) -> np.ndarray:
        return self._cached("base4", lambda: cv2.cvtColor(self.photo, cv2.COLOR_BGR2BGRA))

    @property
    def image4(self) -> np.ndarray:
        return self._cached("image4", lambda: _channels(self._get()[0], 4))

    @property
    def pad(self) -> int:
        return self._get()[1]

    @property
    def border(self) -> int:
        return self._get()[2]

    @property
    def border_value(self) -> tuple:
        return self._get()[3]

    @property
    def padded_built(self) -> bool:
        return self._padded is not None

    def with_photo(self, photo: np.ndarray) -> Source:
        """The same preparation (interpolation, fill and its far field) of another uint8 photo of
        this one's size: a retouched copy (`beyond_jaw.jaw_skin_photo`)."""
        if photo.shape != self.photo.shape:
            raise ValueError(f"with_photo: a photo of shape {photo.shape}, expected {self.photo.shape}")
        src = Source(photo, self._build, self.interpolation, self.fill)
        src.far = self.far
        return src

    def inside(self, lo: tuple[float, float], hi: tuple[float, float]) -> bool:
        """Whether samples with coordinates in [lo, hi] (x, y) and their cubic footprint stay
        inside the photo."""
        return lo[0] >= 1 and lo[1] >= 1 and hi[0] <= self.width - 3 and hi[1] <= self.height - 3


def _channels(img: np.ndarray, n: int) -> np.ndarray:
    """uint8 BGR (n = 3) or BGRA (n = 4) view of a BGR or BGRA image (converted if need be)."""
    if img.shape[2] == n:
        return img
    return cv2.cvtColor(img, cv2.COLOR_BGR2BGRA if n == 4 else cv2.COLOR_BGRA2BGR)


@functools.lru_cache(maxsize=16)
def _fade_weights(h: int, w: int, f: int, frame: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """float32 (h + 2 frame, w + 2 frame) weights (frame: `f` unless given) of the sharp border
    band and of what it fades into: 1 / 0 inside the image, smoothly to 0 / 1 at `f` px outside it."""
    m = f if frame is None else frame
    ys = np.arange(h + 2 * m, dtype=np.float32) - m
    xs = np.arange(w + 2 * m, dtype=np.float32) - m
    dy = np.maximum(np.maximum(-ys, ys - (h - 1)), 0)
    dx = np.maximum(np.maximum(-xs, xs - (w - 1)), 0)
    d = np.hypot(dy[:, None], dx[None, :])
    a = np.clip(1.0 - d / max(f, 1), 0.0, 1.0)
    a = (a * a * (3.0 - 2.0 * a)).astype(np.float32)
    return a, (1.0 - a).astype(np.float32)


def black_border_mask(image: np.ndarray, threshold: int = 10, grow: int = 2, weak: int = 28,
                      reach: int = 3, kernel: str = "auto") -> np.ndarray | None:
    """uint8 (H, W) mask of the near-black regions connected to the image border — the empty
    wedges that aligned/funnelled datasets (e.g. LFW deep-funneled: ~96 % of images, ~10 % of
    the area) carry where their warp left the original photo — or None when there are none.

    Regions of pixels <= `threshold` (all channels) touching the border, extended by up to
    `reach` px into pixels <= `weak` (the JPEG noise at a wedge's edge), plus the pixels <=
    `weak` of the outermost 2 px (thin seams along the border), dilated by `grow` px; of those,
    only what lies outside the convex region of the remaining pixels, with the wedges' blended
    edges (`outside_photo_frame`) and their tips along the border (`_wedge_tips`).

    `kernel`: ``auto`` = facesynth's C pass where built (bit-identical), ``opencv``.
    """
    frame = 2  # the outermost px whose weakly dark pixels count (thin seams)
    if native.use(kernel, "prep") and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        mask = outside_photo_frame(native.black_border_mask(image, threshold, weak, reach, frame, grow))
    else:
        mask = outside_photo_frame(_dark_border_regions(image, threshold, grow, weak, reach, frame))
    return None if mask is None else _wedge_tips(image, mask, frame)


def _brightest(image: np.ndarray) -> np.ndarray:
    """(H, W) each pixel's brightest channel of a (H, W, 3) image, in its dtype (a (H, W) image as
    it is); OpenCV's, where numpy's max over the channel axis is several times slower."""
    return cv2.max(cv2.max(image[..., 0], image[..., 1]), image[..., 2]) if image.ndim == 3 else image


TIP_INWARD = 4  # px inwards of the pixel a border pixel is compared with
TIP_RATIO = 0.7  # darker than this share of it: a wedge's tip


def _wedge_tips(image: np.ndarray, mask: np.ndarray, frame: int) -> np.ndarray:
    """`mask` (uint8 (H, W), changed in place and returned) with the runs of pixels of the
    outermost `frame` px, joined to it, that are darker than `TIP_RATIO` of the pixel `TIP_INWARD`
    px further in: where a wedge narrows to its tip along the border, the warp's blend of black
    and photo lies inside the real pixels' hull, and the out-of-image fill would carry it outwards
    as a dark streak. Works on the four border bands only (each seen as the top one)."""
    h, w = mask.shape
    k = frame - 1 + TIP_INWARD
    if h <= 2 * k or w <= 2 * k:
        return mask

    # each border band as the top one: rows 0 .. k from the border inwards
    for b, m in ((_brightest(image[:k + 1]), mask), (_brightest(image[h - 1 - k:])[::-1], mask[::-1]),
                 (_brightest(image[:, :k + 1]).T, mask.T), (_brightest(image[:, w - 1 - k:])[:, ::-1].T, mask[:, ::-1].T)):
        dark = b[:frame] < TIP_RATIO * b[k]
        if not dark.any():
            continue
        band = np.ascontiguousarray(m[:frame + 1])
        both = band.copy()
        both[:frame] |= dark.astype(np.uint8)
        n, labels = cv2.connectedComponents(both, connectivity=8)
        joined = np.zeros(n, bool)
        joined[labels[band > 0]] = True
        joined[0] = False
        m[:frame] |= (dark & joined[labels[:frame]]).astype(np.uint8)
    return mask


WEDGE_SEAM = 1  # px of the photo along a wedge's edge that count as outside too (`outside_photo_frame`)


def outside_photo_frame(mask: np.ndarray | None) -> np.ndarray | None:
    """The part of a dark-border `mask` outside the convex hull of the pixels it leaves, grown by
    `WEDGE_SEAM` px (or None when nothing is left).

    An aligning warp maps the original photo's rectangle to a convex quadrilateral, so what it
    leaves empty lies outside the convex region of the real pixels; dark hair, clothes or
    shadows that touch the border bite into that region from inside and are real content (an
    inpainted blur there is a brown smudge under the chin, over the shoulders). The hull runs
    through the outermost real pixels, and along a wedge's edge those are the warp's blend of
    black and photo: kept, they are a dark line beside the fill, which a view's background
    shows stretched into a thin dark stroke."""
    if mask is None:
        return None
    contours, _ = cv2.findContours((mask == 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    # the real pixels' regions; not the specks of JPEG noise in a wedge (they would widen the hull)
    big = [c for c in contours if cv2.contourArea(c) >= 0.01 * mask.size]
    if not big:
        return mask
    hull = cv2.convexHull(np.concatenate(big))
    inside = np.zeros_like(mask)
    cv2.fillConvexPoly(inside, hull, 1)
    mask = mask & (1 - inside)
    if not mask.any():
        return None
    return cv2.dilate(mask, np.ones((2 * WEDGE_SEAM + 1,) * 2, np.uint8)) if WEDGE_SEAM > 0 else mask


def _dark_border_regions(image: np.ndarray, threshold: int, grow: int, weak: int, reach: int,
                         frame: int) -> np.ndarray | None:
    """`black_border_mask` before `outside_photo_frame`, in numpy/OpenCV (the C pass's twin)."""
    # no dark pixel on the border: no wedge (checked on the border alone: most photos stop here)
    edge = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    if not (edge.max(1) <= threshold).any():
        return None
    brightest = _brightest(image)  # a pixel is dark when its brightest channel is
    strong = cv2.threshold(brightest, threshold, 255, cv2.THRESH_BINARY_INV)[1]
    # connected components on a max-pooled half-resolution copy (4x cheaper; thin strips survive)
    half = np.ascontiguousarray(cv2.dilate(strong, np.ones((2, 2), np.uint8))[::2, ::2])
    n, labels = cv2.connectedComponents(half, connectivity=8)
    lut = np.zeros(n, np.uint8)
    lut[np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])] = 255
    lut[0] = 0  # label 0 is the non-dark pixels
    mask = lut[labels]
    if not mask.any():
        return None
    h, w = strong.shape
    mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST) & strong
    dark = cv2.threshold(brightest, weak, 255, cv2.THRESH_BINARY_INV)[1]
    mask = cv2.dilate(mask, np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)) & dark | mask
    # the funnelling warp also leaves thin dark seams along the border (values just above
    # `threshold`): dark pixels of the outermost 2 px count too
    f = frame
    edge = np.zeros_like(mask)
    edge[:f], edge[-f:], edge[:, :f], edge[:, -f:] = 255, 255, 255, 255
    mask |= edge & dark
    mask = (mask > 0).astype(np.uint8)
    if grow > 0:
        mask = cv2.dilate(mask, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    return mask


def _shrink(img: np.ndarray, k: int, kernel: str = "auto") -> np.ndarray:
    """Area-average by an integer factor k (crops the remainder: OpenCV's fast path).
    `kernel`: ``auto`` = facesynth's C block mean where built (bit-identical for k > 2; OpenCV's
    k = 2 path rounds half up, so that stays on OpenCV), ``opencv``."""
    h, w = img.shape[:2]
    hk, wk = max(1, h // k), max(1, w // k)
    if h < k or w < k:
        return cv2.resize(img, (wk, hk), interpolation=cv2.INTER_AREA)
    if native.use(kernel, "prep") and k > 2 and img.dtype == np.uint8:
        return native.shrink_area(img, k)
    return cv2.resize(img[:hk * k, :wk * k], (wk, hk), interpolation=cv2.INTER_AREA)


def fill_masked(image: np.ndarray, mask: np.ndarray, return_small: bool = False, kernel: str = "auto"):
    """Copy of `image` whose `mask` pixels are replaced by a smooth fill from the valid
    neighbourhood (Telea inpainting on a 1/SHRINK-size copy, upsampled): cheap, and what is
    filled is background far from the face. With `return_small`, also that filled small copy
    (the smooth out-of-image fill reuses it). `kernel`: as in `_shrink` (the same result)."""
    h, w = image.shape[:2]
    small = _shrink(image, SHRINK, kernel)
    smask = (_shrink(mask, SHRINK, kernel) > 0).astype(np.uint8)
    small = cv2.inpaint(small, smask, 2, cv2.INPAINT_TELEA)
    fill = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    out = image.copy()
    cv2.copyTo(fill, mask, out)
    return (out, small) if return_small else out


def _sampling(img: np.ndarray, interpolation: str) -> np.ndarray:
    # cubic remap is fastest on float32 in OpenCV (no fixed-point path); linear on uint8
    return img.astype(np.float32) if interpolation == "cubic" else img


def prepare_source(image: np.ndarray, interpolation: str = "cubic", fill: str = "extend",
                   pad: float = 0.25, fade: float = 0.1, fill_value=(0, 0, 0),
                   black_borders: bool = True, black_threshold: int = 10, kernel: str = "auto") -> Source:
    """Prepare an input image for sampling with the out-of-image `fill` strategy (module docs).

    Args:
        image: uint8 (H, W, 3) BGR.
        interpolation: ``cubic`` or ``linear`` (decides the sampling dtype).
        fill: ``extend`` | ``smooth`` | ``reflect`` | ``replicate`` | ``constant``.
        pad: pad width as a fraction of max(H, W) (``extend``, ``smooth`` and ``reflect``).
        fade: ``extend`` / ``smooth`` fade-out width as a fraction of max(H, W) (at most `pad`).
        fill_value: BGR colour for ``constant``.
        black_borders: treat near-black regions touching the border (`black_border_mask`) as
            outside the photo and fill them smoothly first (`fill_masked`).
        black_threshold: the near-black level for that.
        kernel: ``auto`` = facesynth's C passes where built for the black-border mask and the
            1/8 copies (bit-identical) and the ``extend`` / ``smooth`` pad (BGRA for the fused kernel; within
            one grey level of OpenCV's); ``opencv`` = numpy/OpenCV (``render.kernel: opencv``).
    """
    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    small = None
    if black_borders:
        mask = black_border_mask(image, black_threshold, kernel=kernel)
        if mask is not None:
            image, small = fill_masked(image, mask, return_small=True, kernel=kernel)
    # the C pad writes BGRA from the BGRA photo: what the fused cubic kernel samples
    native_pad = native.use(kernel, "prep") and fill in PADDED_FILLS and interpolation == "cubic"
    build = functools.partial(_pad_source, fill, pad, fade, fill_value, small, native_pad)
    src = Source(image, build, interpolation, fill)
    src.far = fade * max(image.shape[:2]) if fill in PADDED_FILLS else 0.0
    return src


def _pad_source(fill: str, pad: float, fade: float, fill_value, small, native_pad: bool, source: Source) -> tuple:
    return _pad_image(source.photo, fill, pad, fade, fill_value, small, source.base4 if native_pad else None)


def _pad_image(image: np.ndarray, fill: str, pad: float, fade: float, fill_value,
               small: np.ndarray | None = None, photo4: np.ndarray | None = None) -> tuple[np.ndarray, int, int, tuple]:
    """(uint8 padded image, pad px, cv2 border mode, border colour).
    `small`: the image shrunk by SHRINK when already at hand (`fill_masked`).
    `photo4`: the photo as uint8 BGRA (H, W, 4): build the ``extend`` / ``smooth`` padded copy with the C
    pass, as BGRA (the fused kernel's input)."""
    h, w = image.shape[:2]
    p = max(2, int(math.ceil(pad * max(h, w)))) if fill in PADDED_FILLS + ("reflect",) else 2
    if fill == "constant":
        value = tuple(float(v) for v in fill_value)
        img = cv2.copyMakeBorder(image, p, p, p, p, cv2.BORDER_CONSTANT, value=value)
        return img, p, cv2.BORDER_CONSTANT, value
    if fill == "replicate":
        img = cv2.copyMakeBorder(image, p, p, p, p, cv2.BORDER_REPLICATE)
        return img, p, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)
    if fill == "reflect":
        return cv2.copyMakeBorder(image, p, p, p, p, cv2.BORDER_REFLECT_101), p, cv2.BORDER_REFLECT_101, (0.0, 0.0, 0.0)
    # extend / smooth: the far field from a 1/8 copy (cheap; a blurred colour field is smooth
    # anyway) scaled up around the photo, and the photo's border (carried out or mirrored) fading
    # into it over a band of f px
    H, W = h + 2 * p, w + 2 * p
    k = SHRINK
    if small is None:
        small = _shrink(image, k, "auto" if photo4 is not None else "opencv")
    sp = max(1, int(round(p / k)))
    small = _extend_far(small, sp) if fill == "extend" else cv2.copyMakeBorder(small, sp, sp, sp, sp, cv2.BORDER_REFLECT_101)
    small = cv2.GaussianBlur(small, (0, 0), sigmaX=FAR_SIGMA)
    f = min(p, max(1, int(round(fade * max(h, w)))))
    mirror = fill == "smooth"
    if photo4 is not None:
        loop = None if mirror else _smoothed_loop(photo4, f)
        return native.smooth_pad(photo4, loop, small, p, f, mirror, _raw_band(f)), p, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)
    out = np.empty((H, W, 3), np.uint8)
    out[p:p + h, p:p + w] = image
    # the far field only where it shows (the four sides of the photo): the same samples as one
    # cv2.resize of `small` to (W, H), without scaling up the part the photo covers
    ax, ay = small.shape[1] / W, small.shape[0] / H
    for y0, y1, x0, x1 in ((0, p, 0, W), (p + h, H, 0, W), (p, p + h, 0, p), (p, p + h, p + w, W)):
        A = np.array([[ax, 0.0, (x0 + 0.5) * ax - 0.5], [0.0, ay, (y0 + 0.5) * ay - 0.5]])
        out[y0:y1, x0:x1] = cv2.warpAffine(small, A, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                           borderMode=cv2.BORDER_REPLICATE)
    wa, wb = _fade_weights(h, w, f)
    o = p - f  # the band's origin in the padded frame
    if mirror:
        bands = _border_band(image, f, cv2.BORDER_REFLECT_101)
    else:  # the raw border giving way to the smoothed one over the first third of the band
        wr, ws = _fade_weights(h, w, _raw_band(f), f)
        ring = image.copy()
        loop = _smoothed_loop(image, f)
        if loop is not None:
            _set_loop(ring, loop)
        bands = [(ys, xs, cv2.blendLinear(np.float32(e), np.float32(r), wr[ys, xs], ws[ys, xs]))
                 for (ys, xs, e), (_, _, r) in zip(_border_band(image, f, cv2.BORDER_REPLICATE),
                                                   _border_band(ring, f, cv2.BORDER_REPLICATE))]
    for ys, xs, edge in bands:
        # blend in float: OpenCV's float blend is 3x faster than its uint8 one
        dst = (slice(ys.start + o, ys.stop + o), slice(xs.start + o, xs.stop + o))
        out[dst] = cv2.convertScaleAbs(cv2.blendLinear(np.float32(edge), np.float32(out[dst]), wa[ys, xs], wb[ys, xs]))
    return out, p, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)


RAW_BAND = 1 / 3  # extend: share of the fade band over which the raw border gives way to the smoothed one
RING_SIGMA = 0.5  # extend: sigma of that smoothing along the border, per px of the fade band


def _raw_band(f: int) -> int:
    return max(1, int(RAW_BAND * f))


def _smoothed_loop(image: np.ndarray, f: int) -> np.ndarray | None:
    """(2 (h + w) - 4, c) uint8: the photo's outermost pixels as one closed loop (top row left to
    right, right column down, bottom row right to left, left column up), smoothed along it
    (Gaussian, sigma f / 2 px, around the corners): what the ``extend`` band carries out beyond
    its first px, so a thin feature cut by the frame (a nose tip, a strand of hair) is not drawn
    out as a stripe. None for photos thinner than 2 px (the raw border alone)."""
    if min(image.shape[:2]) < 2:
        return None
    loop = np.concatenate([image[0], image[1:, -1], image[-1, -2::-1], image[-2:0:-1, 0]])
    return _blur_loop(loop, max(1.0, RING_SIGMA * f))


def _set_loop(image: np.ndarray, loop: np.ndarray) -> None:
    """Write a `_smoothed_loop` back onto `image`'s outermost pixels."""
    h, w = image.shape[:2]
    image[0] = loop[:w]
    image[1:, -1] = loop[w:w + h - 1]
    image[-1, -2::-1] = loop[w + h - 1:2 * w + h - 2]
    image[-2:0:-1, 0] = loop[2 * w + h - 2:]


def _blur_loop(loop: np.ndarray, sigma: float) -> np.ndarray:
    """(n, c) values on a closed loop, smoothed along it: two box filters of the width whose
    triangle kernel has standard deviation `sigma` samples (O(n) whatever `sigma`)."""
    n = len(loop)
    k = min(2 * int(round(math.sqrt(6.0 * sigma * sigma + 1.0) / 2.0)) + 1, 2 * n - 1)  # odd
    r = k  # two passes of half-width k // 2 each reach k - 1 samples round the loop
    wrapped = (np.concatenate([loop[n - r:], loop, loop[:r]]) if r <= n else loop[np.arange(-r, n + r) % n])[None]
    once = cv2.blur(wrapped, (k, 1), borderType=cv2.BORDER_REPLICATE)
    return cv2.blur(once, (k, 1), borderType=cv2.BORDER_REPLICATE)[0, r:r + n]


def _extend_far(small: np.ndarray, sp: int) -> np.ndarray:
    """uint8 `small` (h, w, 3) padded by `sp` px on each side, nothing mirrored: each side's
    border line carried outward, smoothed along the border with a Gaussian whose sigma grows
    with the distance (`_spread`), first left and right, then top and bottom over the full
    width (so the corners extend the side strips). A point outside thus takes the colour of
    the border nearest it, averaged over a stretch of the border that grows with its distance:
    the background beside a cut face stays background, and a cut feature fades into it."""
    lr = _spread(np.stack([small[:, 0], small[:, -1]]), sp)  # (sp, 2, h, 3): distance j + 1 at j
    mid = np.concatenate([lr[::-1, 0].transpose(1, 0, 2), np.float32(small), lr[:, 1].transpose(1, 0, 2)], axis=1)
    tb = _spread(np.stack([mid[0], mid[-1]]), sp)
    out = np.concatenate([tb[::-1, 0], mid, tb[:, 1]], axis=0)
    return cv2.convertScaleAbs(out)  # rounded, saturated


# extend: sigma of the far field's along-border smoothing per px of distance outside the photo
# (small-copy px). Chosen on the quality bench: streaks perpendicular to the border (less
# smoothing) cost HOG detections in front of a turned face; 4 finds more than the mirror did.
SPREAD = 4.0


def _spread(lines: np.ndarray, sp: int) -> np.ndarray:
    """float32 (sp, k, n, 3): the k (n, 3) border `lines` smoothed along themselves, at distance
    j + 1 from the border (index j) with sigma about SPREAD (j + 1) px: interpolated between
    copies smoothed with sigmas SPREAD 2^i (log-linearly in the distance). It is linear in the
    lines: on a small copy (LFW's: 31 samples, 8 px of pad) one product with `_spread_weights`,
    a tenth of the time of the blurs; on larger ones, whose matrix would grow as sp n^2, the
    blurs themselves (the same values to float rounding)."""
    k, n = lines.shape[:2]
    rows = np.float32(lines)
    if sp * n * n <= SPREAD_MATRIX_MAX:
        flat = rows.transpose(1, 0, 2).reshape(n, -1)  # (n, k * 3)
        return (_spread_weights(n, sp) @ flat).reshape(sp, n, k, 3).transpose(0, 2, 1, 3)
    lo, hi, t = _spread_taps(sp)
    lev = np.stack([cv2.GaussianBlur(rows, (2 * min(int(3 * SPREAD * 2 ** i), n - 1) + 1, 1), sigmaX=SPREAD * 2 ** i,
                                     sigmaY=0, borderType=cv2.BORDER_REPLICATE) for i in range(int(hi[-1]) + 1)])
    return lev[lo] * (1 - t) + lev[hi] * t


SPREAD_MATRIX_MAX = 1 << 17  # elements of `_spread_weights`' matrix (512 kB) beyond which the blurs are used


@functools.lru_cache(maxsize=16)
def _spread_weights(n: int, sp: int) -> np.ndarray:
    """float32 (sp * n, n): row j * n + x gives, over a line of n samples, `_spread`'s value at
    sample x and distance j + 1: per level i the Gaussian of sigma SPREAD 2^i (truncated at 3
    sigma and at the line's length, the border replicated: cv2.GaussianBlur's taps), the two
    levels around the distance mixed by `_spread_taps`' weight."""
    lo, hi, t = _spread_taps(sp)
    x = np.arange(n)
    levels = []
    for i in range(int(hi[-1]) + 1):
        sigma = SPREAD * 2 ** i
        m = np.arange(-min(int(3 * sigma), n - 1), min(int(3 * sigma), n - 1) + 1)
        g = np.exp(-(m * m) / (2.0 * sigma * sigma))
        W = np.zeros((n, n))
        np.add.at(W, (np.repeat(x, len(m)), np.clip(x[:, None] + m, 0, n - 1).reshape(-1)), np.tile(g / g.sum(), n))
        levels.append(W)
    L = np.stack(levels)
    w = t.reshape(-1, 1, 1).astype(np.float64)
    return np.ascontiguousarray((L[lo] * (1 - w) + L[hi] * w).reshape(sp * n, n), np.float32)


@functools.lru_cache(maxsize=16)
def _spread_taps(sp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per distance j + 1 (j < sp): the two smoothing levels of `_spread` around it and the
    weight of the upper one, float32 (sp, 1, 1, 1)."""
    u = np.log2(np.arange(1, sp + 1, dtype=np.float32))
    lo = np.floor(u).astype(int)
    hi = np.minimum(lo + 1, max(0, math.ceil(u[-1])))
    t = np.where(hi > lo, u - lo, 0).astype(np.float32).reshape(-1, 1, 1, 1)
    return lo, hi, t


def _border_band(image: np.ndarray, f: int, r: int):
    """The band of `f` px around the photo of its extension across the border by the cv2 border
    mode `r` (reflect-101: the mirror; replicate: the border pixels carried out) as four strips:
    (rows, cols) in the (h + 2f, w + 2f) frame of the photo with the band, and the strip; top
    and bottom include the corners."""
    h, w = image.shape[:2]
    if min(h, w) <= f + 1:  # a band wider than the photo: extend it whole
        m = cv2.copyMakeBorder(image, f, f, f, f, r)
        strips = [m[:f], m[h + f:], m[f:h + f, :f], m[f:h + f, w + f:]]
    else:  # extend only the photo's edges
        strips = [cv2.copyMakeBorder(image[:f + 1], f, 0, f, f, r)[:f],
                  cv2.copyMakeBorder(image[h - f - 1:], 0, f, f, f, r)[f + 1:],
                  cv2.copyMakeBorder(image[:, :f + 1], 0, 0, f, 0, r)[:, :f],
                  cv2.copyMakeBorder(image[:, w - f - 1:], 0, 0, 0, f, r)[:, f + 1:]]
    slices = [(slice(0, f), slice(0, w + 2 * f)), (slice(h + f, h + 2 * f), slice(0, w + 2 * f)),
              (slice(f, h + f), slice(0, f)), (slice(f, h + f), slice(w + f, w + 2 * f))]
    return [(ys, xs, m) for (ys, xs), m in zip(slices, strips)]


def reduce_photo(image: np.ndarray, landmarks: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """uint8 (H, W, C) `image` reduced by `factor` (< 1) by area averaging, and its (68, 2)
    landmarks (px, pixel centres at integers) where they lie in it. A view samples the photo
    point by point (bicubic): where the photo is finer than the view, every view pixel reads one
    photo pixel's grain and the edges of hair and glasses step, so the photo is averaged down
    once first (float32 landmarks; NaN stays NaN)."""
    h, w = image.shape[:2]
    w2, h2 = max(1, int(round(w * factor))), max(1, int(round(h * factor)))
    small = DecodedImage(cv2.resize(image, (w2, h2), interpolation=cv2.INTER_AREA), (w, h), (w2 / w, h2 / h))
    return small.image, small.to_decoded(landmarks)


def flip_input(image: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror an image and its (68, 2) landmarks (with the iBUG left/right permutation)."""
    return cv2.flip(image, 1), ibug.flip_landmarks(landmarks, image.shape[1])


def should_flip(input_yaw: float, baked_side: int) -> bool:
    """Flip when the face shows the other side than the baked tables (`baked_side` +1 / -1,
    0 when tables cover both sides)."""
    return baked_side != 0 and input_yaw * baked_side < 0

