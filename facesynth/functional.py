"""Pure functional render core (paper Sec. IV-B): numpy arrays in, numpy arrays out.

Rendering a view is a 2D warp: project the baked table's 3D points with the input camera
M = K^I [R | t] (Eq. 2) and sample the input image there with one ``cv2.remap`` (H x W maps).
Everything that does not depend on the input is computed once per table (`prepare_table`);
everything that depends on the input but not on the view once per image (`prepare_source`).
Cubic views go through facesynth's fused C kernel when it is built (`sample_cubic`: projection
and sampling in one pass, ~2x faster); `kernel="opencv"` and linear views use cv2.remap.

Out-of-image fill (``fill``): points of the head and background planes often project outside
the input photo. The input is padded once per image and sampled in the padded frame:
- ``smooth`` (default): the image mirrored across its border (OpenCV reflect-101) fading,
  over ``fade`` of the image size, into a heavily blurred copy of that mirror, and the blurred
  colour replicated beyond the pad. No holes, no replicate streaks, and no sharp mirrored
  second face far from the border.
- ``reflect``: the plain mirror (sharp, may duplicate features near tight crops).
- ``replicate``: OpenCV border replicate (the paper's behaviour: streaks).
- ``constant``: a constant ``fill_value`` (visible holes; for debugging / masks).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from . import ibug
from .tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_NONE, LookupTable

try:  # the optional C kernels (setup.py builds them when a compiler is there)
    from . import _kernels as _kernel
except ImportError:  # pragma: no cover - depends on the build
    _kernel = None

INTERPOLATIONS = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR}
KERNELS = ("auto", "opencv")
KERNEL_ISAS = {1: "avx2", 2: "avx512"}  # the fused kernel's variants (identical results)
# which variant sample_cubic runs: 0 = the best this CPU has (tests pin each in turn)
kernel_isa = 0
# fills whose beyond-the-pad border is a clamp (what the fused kernel does)
_KERNEL_FILLS = ("smooth", "replicate", "constant")

FILLS = ("smooth", "reflect", "replicate", "constant")
CONTEXTS = ("head+background", "face")

# |input yaw| -> target yaws, first rule with |yaw| < max_yaw wins (the paper's code's choice).
DEFAULT_NEAR_VIEW = (
    {"max_yaw": 15.0, "yaws": "all"},
    {"max_yaw": 40.0, "yaws": [40.0, 55.0, 75.0]},
    {"max_yaw": 181.0, "yaws": [55.0, 75.0]},
)


# --------------------------------------------------------------------------- input side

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

    `build_padded(source)` returns (uint8 padded copy, BGR or BGRA; pad; border; colour).
    """

    def __init__(self, photo: np.ndarray, build_padded, interpolation: str = "cubic", fill: str = "smooth"):
        self.photo = photo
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

    def inside(self, lo: tuple[float, float], hi: tuple[float, float]) -> bool:
        """Whether samples with coordinates in [lo, hi] (x, y) and their cubic footprint stay
        inside the photo."""
        return lo[0] >= 1 and lo[1] >= 1 and hi[0] <= self.width - 3 and hi[1] <= self.height - 3


def _channels(img: np.ndarray, n: int) -> np.ndarray:
    """uint8 BGR (n = 3) or BGRA (n = 4) view of a BGR or BGRA image (converted if need be)."""
    if img.shape[2] == n:
        return img
    return cv2.cvtColor(img, cv2.COLOR_BGR2BGRA if n == 4 else cv2.COLOR_BGRA2BGR)


def prep_native_available() -> bool:
    """Whether facesynth's C input-preparation passes (black-border mask, block mean, smooth
    pad; any CPU) are built."""
    return _kernel is not None and hasattr(_kernel, "shrink_area")


@functools.lru_cache(maxsize=16)
def _fade_weights(h: int, w: int, f: int) -> tuple[np.ndarray, np.ndarray]:
    """float32 (h + 2f, w + 2f) weights of the sharp mirror and of the blurred copy: 1 / 0
    inside the image, smoothly to 0 / 1 at `f` px outside it."""
    ys = np.arange(h + 2 * f, dtype=np.float32) - f
    xs = np.arange(w + 2 * f, dtype=np.float32) - f
    dy = np.maximum(np.maximum(-ys, ys - (h - 1)), 0)
    dx = np.maximum(np.maximum(-xs, xs - (w - 1)), 0)
    d = np.hypot(dy[:, None], dx[None, :])
    a = np.clip(1.0 - d / max(f, 1), 0.0, 1.0)
    a = (a * a * (3.0 - 2.0 * a)).astype(np.float32)
    return a, (1.0 - a).astype(np.float32)


def black_border_mask(image: np.ndarray, threshold: int = 10, grow: int = 2, weak: int = 28,
                      reach: int = 3, native: bool | None = None) -> np.ndarray | None:
    """uint8 (H, W) mask of the near-black regions connected to the image border — the empty
    wedges that aligned/funnelled datasets (e.g. LFW deep-funneled: ~96 % of images, ~10 % of
    the area) carry where their warp left the original photo — or None when there are none.

    Regions of pixels <= `threshold` (all channels) touching the border, extended by up to
    `reach` px into pixels <= `weak` (the JPEG noise at a wedge's edge), plus the pixels <=
    `weak` of the outermost 2 px (thin seams along the border), dilated by `grow` px.

    `native`: facesynth's C pass (bit-identical, ~2x faster; None = when built), else OpenCV.
    """
    frame = 2  # the outermost px whose weakly dark pixels count (thin seams)
    if native is None:
        native = prep_native_available()
    if native and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        h, w = image.shape[:2]
        out = np.empty((h, w), np.uint8)
        found = _kernel.black_border_mask(np.ascontiguousarray(image), h, w, int(threshold), int(weak), int(reach),
                                          frame, int(grow), out)
        return out if found else None
    # no dark pixel on the border: no wedge (checked on the border alone: most photos stop here)
    edge = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    if not (edge.max(1) <= threshold).any():
        return None
    b, g, r = cv2.split(image)
    brightest = cv2.max(cv2.max(b, g), r)  # a pixel is dark when its brightest channel is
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


def _shrink(img: np.ndarray, k: int, native: bool = False) -> np.ndarray:
    """Area-average by an integer factor k (crops the remainder: OpenCV's fast path).
    `native`: facesynth's C block mean (bit-identical for k > 2; OpenCV's k = 2 path rounds
    half up, so that stays on OpenCV)."""
    h, w = img.shape[:2]
    hk, wk = max(1, h // k), max(1, w // k)
    if h < k or w < k:
        return cv2.resize(img, (wk, hk), interpolation=cv2.INTER_AREA)
    if native and k > 2 and img.dtype == np.uint8:
        c = img.shape[2] if img.ndim == 3 else 1
        out = np.empty((hk, wk) + img.shape[2:], np.uint8)
        _kernel.shrink_area(np.ascontiguousarray(img), h, w, c, k, out)
        return out
    return cv2.resize(img[:hk * k, :wk * k], (wk, hk), interpolation=cv2.INTER_AREA)


SHRINK = 8  # the factor of the small copies the fills are computed on


def fill_masked(image: np.ndarray, mask: np.ndarray, return_small: bool = False, native: bool = False):
    """Copy of `image` whose `mask` pixels are replaced by a smooth fill from the valid
    neighbourhood (Telea inpainting on a 1/SHRINK-size copy, upsampled): cheap, and what is
    filled is background far from the face. With `return_small`, also that filled small copy
    (the smooth out-of-image fill reuses it). `native`: shrink with the C block mean (the
    same result)."""
    h, w = image.shape[:2]
    small = _shrink(image, SHRINK, native)
    smask = (_shrink(mask, SHRINK, native) > 0).astype(np.uint8)
    small = cv2.inpaint(small, smask, 2, cv2.INPAINT_TELEA)
    fill = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    out = image.copy()
    cv2.copyTo(fill, mask, out)
    return (out, small) if return_small else out


def _sampling(img: np.ndarray, interpolation: str) -> np.ndarray:
    # cubic remap is fastest on float32 in OpenCV (no fixed-point path); linear on uint8
    return img.astype(np.float32) if interpolation == "cubic" else img


def prepare_source(image: np.ndarray, interpolation: str = "cubic", fill: str = "smooth",
                   pad: float = 0.25, fade: float = 0.1, fill_value=(0, 0, 0),
                   black_borders: bool = True, black_threshold: int = 10, native: bool | None = None) -> Source:
    """Prepare an input image for sampling with the out-of-image `fill` strategy (module docs).

    Args:
        image: uint8 (H, W, 3) BGR.
        interpolation: ``cubic`` or ``linear`` (decides the sampling dtype).
        fill: ``smooth`` | ``reflect`` | ``replicate`` | ``constant``.
        pad: pad width as a fraction of max(H, W) (``smooth`` and ``reflect``).
        fade: ``smooth`` fade-out width as a fraction of max(H, W) (at most `pad`).
        fill_value: BGR colour for ``constant``.
        black_borders: treat near-black regions touching the border (`black_border_mask`) as
            outside the photo and fill them smoothly first (`fill_masked`).
        black_threshold: the near-black level for that.
        native: facesynth's C passes for the black-border mask and the 1/8 copies
            (bit-identical) and the ``smooth`` pad (BGRA for the fused kernel; within one grey
            level of OpenCV's); None = when built. False: numpy/OpenCV (``render.kernel: opencv``).
    """
    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    if native is None:
        native = prep_native_available()
    small = None
    if black_borders:
        mask = black_border_mask(image, black_threshold, native=native)
        if mask is not None:
            image, small = fill_masked(image, mask, return_small=True, native=native)
    # the C pad writes BGRA from the BGRA photo: what the fused cubic kernel samples
    native_pad = bool(native) and fill == "smooth" and interpolation == "cubic"
    build = functools.partial(_pad_source, fill, pad, fade, fill_value, small, native_pad)
    return Source(image, build, interpolation, fill)


def _pad_source(fill: str, pad: float, fade: float, fill_value, small, native: bool, source: Source) -> tuple:
    return _pad_image(source.photo, fill, pad, fade, fill_value, small, source.base4 if native else None)


def _pad_image(image: np.ndarray, fill: str, pad: float, fade: float, fill_value,
               small: np.ndarray | None = None, photo4: np.ndarray | None = None) -> tuple[np.ndarray, int, int, tuple]:
    """(uint8 padded image, pad px, cv2 border mode, border colour).
    `small`: the image shrunk by SHRINK when already at hand (`fill_masked`).
    `photo4`: the photo as uint8 BGRA (H, W, 4): build the ``smooth`` padded copy with the C
    pass, as BGRA (the fused kernel's input)."""
    h, w = image.shape[:2]
    p = max(2, int(math.ceil(pad * max(h, w)))) if fill in ("smooth", "reflect") else 2
    if fill == "constant":
        value = tuple(float(v) for v in fill_value)
        img = cv2.copyMakeBorder(image, p, p, p, p, cv2.BORDER_CONSTANT, value=value)
        return img, p, cv2.BORDER_CONSTANT, value
    if fill == "replicate":
        img = cv2.copyMakeBorder(image, p, p, p, p, cv2.BORDER_REPLICATE)
        return img, p, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)
    if fill == "reflect":
        return cv2.copyMakeBorder(image, p, p, p, p, cv2.BORDER_REFLECT_101), p, cv2.BORDER_REFLECT_101, (0.0, 0.0, 0.0)
    # smooth: a blurred 1/8 copy of the mirrored photo (cheap; a blurred colour field is smooth
    # anyway) scaled up around the photo, and the sharp mirror fading into it over a band of f px
    H, W = h + 2 * p, w + 2 * p
    k = SHRINK
    if small is None:
        small = _shrink(image, k, photo4 is not None)
    sp = max(1, int(round(p / k)))
    small = cv2.copyMakeBorder(small, sp, sp, sp, sp, cv2.BORDER_REFLECT_101)
    small = cv2.GaussianBlur(small, (0, 0), sigmaX=1.5)
    f = min(p, max(1, int(round(fade * max(h, w)))))
    if photo4 is not None:
        out = np.empty((H, W, 4), np.uint8)
        _kernel.smooth_pad(photo4, h, w, small, small.shape[0], small.shape[1], p, f, out)
        return out, p, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)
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
    for ys, xs, mirror in _mirror_band(image, f):
        # blend in float: OpenCV's float blend is 3x faster than its uint8 one
        dst = (slice(ys.start + o, ys.stop + o), slice(xs.start + o, xs.stop + o))
        out[dst] = cv2.convertScaleAbs(cv2.blendLinear(np.float32(mirror), np.float32(out[dst]), wa[ys, xs], wb[ys, xs]))
    return out, p, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)


def _mirror_band(image: np.ndarray, f: int):
    """The band of `f` px around the photo of its mirror image across the border (OpenCV
    reflect-101) as four strips: (rows, cols) in the (h + 2f, w + 2f) frame of the photo with
    the band, and the strip; top and bottom include the corners."""
    h, w = image.shape[:2]
    r = cv2.BORDER_REFLECT_101
    if min(h, w) <= f + 1:  # a band wider than the photo: mirror it whole
        m = cv2.copyMakeBorder(image, f, f, f, f, r)
        strips = [m[:f], m[h + f:], m[f:h + f, :f], m[f:h + f, w + f:]]
    else:  # mirror only the photo's edges
        strips = [cv2.copyMakeBorder(image[:f + 1], f, 0, f, f, r)[:f],
                  cv2.copyMakeBorder(image[h - f - 1:], 0, f, f, f, r)[f + 1:],
                  cv2.copyMakeBorder(image[:, :f + 1], 0, 0, f, 0, r)[:, :f],
                  cv2.copyMakeBorder(image[:, w - f - 1:], 0, 0, 0, f, r)[:, f + 1:]]
    slices = [(slice(0, f), slice(0, w + 2 * f)), (slice(h + f, h + 2 * f), slice(0, w + 2 * f)),
              (slice(f, h + f), slice(0, f)), (slice(f, h + f), slice(w + f, w + 2 * f))]
    return [(ys, xs, m) for (ys, xs), m in zip(slices, strips)]


def flip_input(image: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror an image and its (68, 2) landmarks (with the iBUG left/right permutation)."""
    return cv2.flip(image, 1), ibug.flip_landmarks(landmarks, image.shape[1])


def should_flip(input_yaw: float, baked_side: int) -> bool:
    """Flip when the face shows the other side than the baked tables (`baked_side` +1 / -1,
    0 when tables cover both sides)."""
    return baked_side != 0 and input_yaw * baked_side < 0


# --------------------------------------------------------------------------- target choice

def near_view_targets(abs_yaw: float, available: list[float],
                      rules=DEFAULT_NEAR_VIEW) -> list[float]:
    """Target yaws for an input of |yaw| `abs_yaw` (degrees): the first rule with
    ``abs_yaw < max_yaw``; ``yaws: all`` means every available yaw. Yaws that were not baked
    are left out."""
    avail = sorted(set(float(a) for a in available), key=abs)
    for rule in rules:
        if abs_yaw < float(rule["max_yaw"]):
            want = avail if rule["yaws"] == "all" else [float(y) for y in rule["yaws"]]
            return [y for y in avail if any(abs(y - x) < 0.5 for x in want)]
    return []


# --------------------------------------------------------------------------- table side

@dataclass
class Warp:
    """The part of a table one context samples: its bounding box and 3D points.

    Attributes:
        box: (y0, y1, x0, x1) bounding box of the context's pixels in the table frame.
        U: float32 (y1 - y0, x1 - x0, 3) contiguous 3D points (mm); pixels outside the
            context hold the context's mean point so the map stays finite and coherent.
        hole: uint8 (same h, w) 1 on pixels of the box outside the context (they get the
            background colour), or None when there are none.
    """

    box: tuple[int, int, int, int]
    U: np.ndarray
    hole: np.ndarray | None
    _planar: np.ndarray | None = field(default=None, repr=False)

    @property
    def planar(self) -> np.ndarray:
        """float32 (3, h, w) contiguous x, y, z planes of `U` (the fused kernel's input; made on
        first use, so workers on the OpenCV path do not hold it)."""
        if self._planar is None:
            self._planar = np.ascontiguousarray(self.U.transpose(2, 0, 1))
        return self._planar


@dataclass
class SurfaceSamples:
    """Every `stride`-th pixel (of every stride-th row) of a table's chosen region, with its 3D
    point and normal: what per-input tests of how the input camera sees the surface need
    (`_facing`), precomputed so that each is a few mat-vecs.

    Attributes:
        idx: int32 (N,) flat indices of the samples into the (H2, W2) = ceil((H, W) / stride)
            coarse grid; small: (H2, W2).
        P: float32 (N, 3) their 3D points (mm); n: float32 (N, 3) unit normals facing the
            table camera; nP, PP: float32 (N,) n.P and |P|^2.
    """

    idx: np.ndarray
    small: tuple
    P: np.ndarray
    n: np.ndarray
    nP: np.ndarray
    PP: np.ndarray

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


def _surface_samples(table: LookupTable, mask: np.ndarray, stride: int) -> tuple[dict, np.ndarray]:
    """(SurfaceSamples fields, int (N,) flat pixel indices) of the `mask` pixels on the
    stride grid."""
    H, W = mask.shape
    sample = np.zeros((H, W), bool)
    sample[::stride, ::stride] = mask[::stride, ::stride]
    ys, xs = np.nonzero(sample)
    flat = ys * W + xs
    P = np.asarray(table.U, np.float32).reshape(-1, 3)[flat]
    n = np.asarray(table.normal, np.float32).reshape(-1, 3)[flat]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    C = _table_camera_center(table).astype(np.float32)
    n[((C - P) * n).sum(1) < 0] *= -1  # every surface seen by the table camera faces it
    W2 = (W + stride - 1) // stride
    fields = dict(idx=((ys // stride) * W2 + xs // stride).astype(np.int32), small=((H + stride - 1) // stride, W2),
                  P=np.ascontiguousarray(P), n=np.ascontiguousarray(n), nP=(n * P).sum(1).astype(np.float32),
                  PP=(P * P).sum(1).astype(np.float32))
    return fields, flat


@dataclass
class Symmetry(SurfaceSamples):
    """Per-table data of soft symmetry: which pixels may take their mirror's colour.

    Weights are computed on a coarse sample of the pixels (every SYMMETRY_STRIDE-th; they
    are smoothed anyway) and applied at full resolution through `keep_map`, which is exactly 0
    on the eye regions.

    Attributes (besides the `SurfaceSamples`: face / head / back-plane pixels outside the eye
    regions whose mirrored 3D point is seen in this view):
        keep: float32 (N,) 1 far from the eyes, smoothly to 0 at the (mirrored) eye mask.
        both: float32 (L, 1, 3) `P`, its mirror image (x -> -x), then padding to a multiple
            of BOTH_ROW points (`_both`).
        keep_map: float32 (H, W) keep on every pixel, 0 where no mirroring is allowed (eye
            regions, pixels without a valid mirror); keep_map_face: the same, restricted to
            face pixels whose mirror is a face pixel (``face`` context).
        mirror_xy: float32 (H, W, 2) the pixel seeing each pixel's mirrored point (itself where
            there is none), a nearest-neighbour remap map.
        occluders: float32 (M, 1, 3) face/head points (every 2nd pixel) splatted into a depth
            buffer in the input view to find pixels hidden behind the face (e.g. the far side
            of the head behind the nose and cheek), which normals alone cannot see.
        occluder_box: float32 (8, 1, 3) corners of the occluders' bounding box.
        grid: cells across the occluders' extent in that depth buffer (~3 table px a cell).
    """

    keep: np.ndarray
    both: np.ndarray
    keep_map: np.ndarray
    keep_map_face: np.ndarray
    mirror_xy: np.ndarray
    occluders: np.ndarray
    occluder_box: np.ndarray
    grid: int


@dataclass
class Grazing(SurfaceSamples):
    """Per-table data of `destreak`: half-resolution samples of the non-face pixels (head,
    back and side planes) with their normals, to find those the input camera sees at a grazing
    angle — their colour comes from a thin strip of the photo and shows as streaks.

    Attributes (besides the `SurfaceSamples`, stride 2):
        allow: float32 (H, W) 1 on the pixels destreak may change, 0 on the face (exactly).
    """

    allow: np.ndarray


def _grazing(table: LookupTable) -> Grazing | None:
    H, W = table.U.shape[:2]
    U = np.asarray(table.U, np.float32)
    region = np.asarray(table.region)
    ok = np.isfinite(U).all(2) & np.isfinite(np.asarray(table.normal)).all(2) & (region != REGION_NONE) \
        & (region != REGION_FACE)
    fields, flat = _surface_samples(table, ok, 2)
    if not len(flat):
        return None
    return Grazing(**fields, allow=ok.astype(np.float32))


@dataclass(frozen=True)
class DestreakParams:
    """Non-face pixels seen at a grazing angle in the photo (cos(normal, direction to the input
    camera) below `hi`, fully below `lo`) fade into a blurred copy of the view (Gaussian of
    `sigma` px): their colour comes from a thin strip of the photo and would show as streaks."""

    lo: float = 0.05
    hi: float = 0.3
    sigma: float = 6.0


def destreak(view: np.ndarray, cam_center: np.ndarray, g: Grazing, params: DestreakParams) -> np.ndarray:
    """Blend grazing non-face pixels of a rendered view with its blur, in place (see
    `DestreakParams`); face pixels are never changed. Returns `view`."""
    H, W = view.shape[:2]
    w = 1.0 - _smoothstep(params.lo, params.hi, _facing(g, np.asarray(cam_center, np.float32).reshape(3)))
    if not (w > 1.0 / 512).any():
        return view
    small = np.zeros(g.small[0] * g.small[1], np.float32)
    small[g.idx] = w
    wmap = cv2.resize(small.reshape(g.small), (W, H), interpolation=cv2.INTER_LINEAR)
    wmap *= g.allow
    # blur on a 1/4 copy: cheap, and wide enough to wash out stripes
    k = 4
    tiny = cv2.resize(view, (W // k, H // k), interpolation=cv2.INTER_AREA)
    tiny = cv2.GaussianBlur(tiny, (0, 0), params.sigma / k)
    blurred = cv2.resize(tiny, (W, H), interpolation=cv2.INTER_LINEAR)
    cv2.blendLinear(view, blurred, 1.0 - wmap, wmap, dst=view)
    return view


@dataclass
class PreparedTable:
    """A LookupTable with everything input-independent precomputed.

    Attributes:
        name, yaw, pitch, roll, shape_index: from the table.
        size: (H, W) of the view. region: uint8 (H, W); eye_mask: bool (H, W).
        landmarks3d, landmarks_visible: the shape's landmarks and this view's visibility.
        landmarks2d: float32 (68, 2) where the table's camera sees the landmarks (NaN rows
            for jaw points with no fixed vertex).
        warps: context name -> Warp. symmetry: Symmetry or None (not prepared / no face).
        grazing: Grazing (for `destreak`) or None (not prepared / nothing but face).
    """

    name: str
    yaw: float
    pitch: float
    roll: float
    shape_index: int
    size: tuple[int, int]
    region: np.ndarray
    eye_mask: np.ndarray
    landmarks3d: np.ndarray
    landmarks_visible: np.ndarray
    landmarks2d: np.ndarray
    warps: dict = field(default_factory=dict)
    symmetry: Symmetry | None = None
    grazing: Grazing | None = None

    @property
    def nbytes(self) -> int:
        n = self.region.nbytes + self.eye_mask.nbytes
        for w in self.warps.values():
            n += w.U.nbytes + (w.hole.nbytes if w.hole is not None else 0)
            n += w._planar.nbytes if w._planar is not None else 0
        if self.symmetry is not None:
            n += self.symmetry.nbytes
        if self.grazing is not None:
            n += self.grazing.nbytes
        return n


def _warp(U: np.ndarray, mask: np.ndarray) -> Warp | None:
    if not mask.any():
        return None
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
    sub = U[y0:y1, x0:x1].astype(np.float32)
    m = mask[y0:y1, x0:x1]
    hole = None
    if not m.all():
        sub = sub.copy()
        sub[~m] = sub[m].mean(0)
        hole = (~m).astype(np.uint8)
    return Warp((y0, y1, x0, x1), np.ascontiguousarray(sub), hole)


def _table_camera_center(table: LookupTable) -> np.ndarray:
    return -np.asarray(table.R, np.float64).T @ np.asarray(table.t, np.float64).reshape(3)


def _project(P: np.ndarray, K, R, t) -> np.ndarray:
    q = (np.asarray(P, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3)) @ np.asarray(K, np.float64).T
    with np.errstate(invalid="ignore", divide="ignore"):
        return q[..., :2] / q[..., 2:3]


SYMMETRY_REGIONS = (REGION_FACE, REGION_HEAD, REGION_BACK_PLANE)
SYMMETRY_STRIDE = 2  # soft-symmetry weights are computed on every 2nd pixel of every 2nd row


def _box_corners(P: np.ndarray) -> np.ndarray:
    lo, hi = P.min(0), P.max(0)
    c = np.array([[(hi if (k >> i) & 1 else lo)[i] for i in range(3)] for k in range(8)], np.float32)
    return c.reshape(8, 1, 3)


BOTH_ROW = 256  # remap-map row length of `Symmetry.both`


def _both(P: np.ndarray) -> np.ndarray:
    """float32 (L, 1, 3): P (N, 3), its mirror image (x -> -x), then copies of P[0] up to a
    multiple of BOTH_ROW points (so the projected points reshape into a remap map)."""
    both = np.concatenate([P, P * np.array([-1.0, 1.0, 1.0], np.float32)])
    pad = (-len(both)) % BOTH_ROW
    if pad:
        both = np.concatenate([both, np.repeat(P[:1], pad, 0)])
    return np.ascontiguousarray(both.reshape(-1, 1, 3), np.float32)


def _symmetry(table: LookupTable, eye_feather: float, mirror_tol: float,
              regions=SYMMETRY_REGIONS) -> Symmetry | None:
    H, W = table.U.shape[:2]
    U = np.asarray(table.U, np.float32)
    region = np.asarray(table.region)
    finite = np.isfinite(U).all(2)
    solid = finite & ((region == REGION_FACE) | (region == REGION_HEAD))
    valid = finite & np.isin(region, regions)
    if not valid.any():
        return None
    # the pixel that sees each point's mirror image (x -> -x) in this same view
    Um = U * np.array([-1.0, 1.0, 1.0], np.float32)
    q = _project(Um, table.K, table.R, table.t)
    with np.errstate(invalid="ignore"):
        qx, qy = np.rint(q[..., 0]), np.rint(q[..., 1])
        inside = valid & (qx >= 0) & (qx < W) & (qy >= 0) & (qy < H)
    mi = np.where(inside, qy * W + qx, 0).astype(np.int64)
    flatU = U.reshape(-1, 3)
    ok = inside & valid.reshape(-1)[mi].reshape(H, W)
    with np.errstate(invalid="ignore"):
        ok &= np.linalg.norm(flatU[mi].reshape(H, W, 3) - Um, axis=2) < mirror_tol
    eye = np.asarray(table.eye_mask, bool)
    eye_any = eye | (eye.reshape(-1)[mi].reshape(H, W) & ok)
    ok &= ~eye_any  # eye pixels keep their own colour; no pixel takes an eye's colour
    if not ok.any():
        return None
    dist = cv2.distanceTransform((~eye_any).astype(np.uint8), cv2.DIST_L2, 3)
    keep = np.clip(dist / max(eye_feather, 1e-6), 0, 1) if eye_feather > 0 else (dist > 0).astype(np.float32)
    keep = np.where(ok, keep * keep * (3 - 2 * keep), 0).astype(np.float32)
    face = region == REGION_FACE
    keep_face = np.where(face & face.reshape(-1)[mi].reshape(H, W), keep, 0).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    mxy = np.where(ok[..., None], np.stack([mi.reshape(H, W) % W, mi.reshape(H, W) // W], -1),
                   np.stack([xx, yy], -1)).astype(np.float32)
    fields, flat = _surface_samples(table, ok, SYMMETRY_STRIDE)
    # occluders: every second pixel of every second row, ~3 table pixels a depth-buffer cell
    sub = np.zeros_like(solid)
    sub[::2, ::2] = solid[::2, ::2]
    occ = U[sub].reshape(-1, 1, 3)
    sy, sx = np.nonzero(solid)
    grid = int(np.clip(max(np.ptp(sx), np.ptp(sy)) / 3.0, 8, 256))
    return Symmetry(**fields, keep=keep.reshape(-1)[flat].astype(np.float32), both=_both(fields["P"]),
                    keep_map=keep, keep_map_face=keep_face, mirror_xy=np.ascontiguousarray(mxy),
                    occluders=np.ascontiguousarray(occ, np.float32), occluder_box=_box_corners(occ.reshape(-1, 3)),
                    grid=grid)


def prepare_table(table: LookupTable, contexts=CONTEXTS, symmetry: bool = True,
                  eye_feather: float = 3.0, mirror_tol: float = 6.0, grazing: bool = False) -> PreparedTable:
    """Precompute what rendering with `table` needs and does not depend on the input.

    Args:
        table: a baked LookupTable.
        contexts: which of ``head+background`` (every pixel with a 3D point) and ``face``
            (face region only) to prepare.
        symmetry: also prepare soft symmetry (`Symmetry`).
        eye_feather: px over which the mirrored colour fades out towards the eye regions.
        mirror_tol: mm; a pixel's mirror pixel must see a point this close to its mirrored point.
        grazing: also prepare `destreak` (`Grazing`).
    """
    U = np.asarray(table.U, np.float32)
    finite = np.isfinite(U).all(2)
    region = np.asarray(table.region, np.uint8)
    masks = {"head+background": finite & (region != REGION_NONE), "face": finite & (region == REGION_FACE)}
    warps = {}
    for c in contexts:
        if c not in masks:
            raise ValueError(f"context must be one of {CONTEXTS}, got {c!r}")
        w = _warp(U, masks[c])
        if w is not None:
            warps[c] = w
    L3 = np.asarray(table.landmarks3d, np.float32)
    L2 = _project(L3, table.K, table.R, table.t).astype(np.float32)
    return PreparedTable(
        name=table.name, yaw=float(table.yaw), pitch=float(table.pitch), roll=float(table.roll),
        shape_index=int(table.shape_index), size=(U.shape[0], U.shape[1]), region=region.copy(),
        eye_mask=np.asarray(table.eye_mask, bool).copy(), landmarks3d=L3.copy(),
        landmarks_visible=np.asarray(table.landmarks_visible, bool).copy(), landmarks2d=L2,
        warps=warps, symmetry=_symmetry(table, eye_feather, mirror_tol) if symmetry else None,
        grazing=_grazing(table) if grazing and "head+background" in warps else None)


# --------------------------------------------------------------------------- the render

def source_matrix(cam_P: np.ndarray, source: Source) -> np.ndarray:
    """float32 (3, 4): M = K^I [R | t] followed by the shift into the padded source frame."""
    M = np.array(cam_P, np.float32)
    M[:2] += source.pad * M[2]
    return M


def project_table(warp: Warp, M: np.ndarray) -> np.ndarray:
    """Project a warp's 3D points with a 3x4 matrix (Eq. 2) into remap maps.

    cv2.transform applies the 3x4 matrix to the 3-vectors as [x y z 1] (the homogeneous 1 is
    implicit, so U needs no fourth channel); the division is one C++ pass too.
    Returns float32 (h, w, 2) pixel coordinates (x, y) in the frame M maps to.
    """
    h, w = warp.U.shape[:2]
    q = cv2.transform(warp.U, M)
    return cv2.convertPointsFromHomogeneous(q.reshape(-1, 3)).reshape(h, w, 2)


def sampling_maps(source: Source, maps: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, tuple]:
    """(image, maps, border mode, border colour) to remap with, for maps (h, w, 2) in the
    photo's pixels: the photo itself when every sample is inside it, else the padded copy with
    the maps shifted into it (in place)."""
    # one SIMD min/max over x and y together (10x cheaper than per-axis reductions): exact for
    # square photos, conservative otherwise (the padded copy is used a little more often)
    gmin, gmax = cv2.minMaxLoc(maps.reshape(maps.shape[0], -1))[:2]
    side = min(source.width, source.height)
    if gmin >= 1 and gmax <= side - 3:
        return source.base, maps, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)
    maps += np.float32(source.pad)
    return source.image, maps, source.border, source.border_value


def kernel_available() -> bool:
    """Whether the fused cubic kernel (facesynth._kernels) is built and this CPU runs it."""
    return _kernel is not None and bool(_kernel.AVAILABLE)


def kernel_isas() -> list[str]:
    """The fused kernel's variants this CPU runs, slowest first (``[]`` without the kernel)."""
    if not kernel_available():
        return []
    return [name for level, name in KERNEL_ISAS.items() if level <= int(getattr(_kernel, "ISA_LEVEL", 1))]


def _use_kernel(kernel: str, interpolation: str, source: Source) -> bool:
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    return (kernel == "auto" and interpolation == "cubic" and source.fill in _KERNEL_FILLS and kernel_available()
            and min(source.width, source.height) >= 4)  # the kernel reads 4 x 4 footprints of the photo


def sample_cubic(source: Source, U: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The fused kernel: project float32 (3, h, w) planar points U (x, y, z planes, mm) with the
    (3, 4) matrix M (into the photo's pixels) and sample the photo there (cubic, rounded):
    uint8 (h, w, 3). Builds the padded copy only when a sample's footprint leaves the photo."""
    h, w = U.shape[1:]
    n = h * w
    out = np.empty((h, w, 3), np.uint8)
    U = np.ascontiguousarray(U, np.float32)
    M = np.ascontiguousarray(M, np.float64)
    base = source.base4
    H, W = base.shape[:2]
    done = _kernel.cubic(U, M, base, H, W, None, 0, 0, 0, 0, out, kernel_isa)
    if done < n:
        pad4 = source.image4
        _kernel.cubic(U, M, base, H, W, pad4, pad4.shape[0], pad4.shape[1], source.pad, done, out, kernel_isa)
    return out


def _to_uint8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    # cubic ringing below 0 -> 0 in place, then round and saturate (> 255 -> 255) in one pass
    cv2.threshold(img, 0.0, 0.0, cv2.THRESH_TOZERO, dst=img)
    return cv2.convertScaleAbs(img)


def render_view(source: Source, cam_P: np.ndarray, table: PreparedTable, context: str = "head+background",
                interpolation: str = "cubic", background=(0, 0, 0), symmetry=None,
                cam_center: np.ndarray | None = None, destreak_params=None, kernel: str = "auto") -> np.ndarray:
    """Render the input to the table's view (paper Eq. 1-2).

    Args:
        source: the prepared input (`prepare_source`).
        cam_P: float (3, 4) input camera M = K^I [R | t] for this table's shape.
        table: a PreparedTable with `context` prepared.
        context: ``head+background`` or ``face`` (face region on a constant `background`).
        interpolation: ``cubic`` or ``linear``.
        background: BGR colour of pixels with nothing to show.
        symmetry: None, or a `SymmetryParams` to apply soft symmetry (needs `cam_center`).
        cam_center: float (3,) input camera centre in the model frame (mm).
        destreak_params: None, or `DestreakParams` to wash out streaks on grazing non-face
            pixels (head+background context; needs `cam_center` and a prepared `grazing`).
        kernel: ``auto`` samples cubic views with the fused kernel (`sample_cubic`) when it is
            built and the CPU has AVX2/FMA (AVX-512 used where present), and the C soft-symmetry
            passes; ``opencv`` always uses cv2.transform + cv2.remap (and numpy/OpenCV for the
            symmetry). Both give the same view to within one grey level.
    Returns:
        uint8 (H, W, 3) BGR view.
    """
    warp = table.warps.get(context)
    H, W = table.size
    if warp is None:
        return np.full((H, W, 3), background, np.uint8)
    if _use_kernel(kernel, interpolation, source):
        res = sample_cubic(source, warp.planar, cam_P)
    else:
        img, maps, border, value = sampling_maps(source, project_table(warp, np.asarray(cam_P, np.float32)))
        res = cv2.remap(img, maps, None, INTERPOLATIONS[interpolation], borderMode=border, borderValue=value)
        res = _to_uint8(res)
    if warp.hole is not None:
        cv2.copyTo(np.full_like(res, background), warp.hole, res)  # in place, C++ masked copy
    y0, y1, x0, x1 = warp.box
    if (y0, y1, x0, x1) == (0, H, 0, W):
        out = res
    else:
        out = np.empty((H, W, 3), np.uint8)
        out[:] = background
        out[y0:y1, x0:x1] = res
    if destreak_params is not None and table.grazing is not None and context == "head+background":
        destreak(out, cam_center, table.grazing, destreak_params)
    if symmetry is not None and table.symmetry is not None:
        soft_symmetry(out, cam_center, table.symmetry, symmetry, face_only=context == "face", M=cam_P, kernel=kernel)
    return out


@dataclass(frozen=True)
class SymmetryParams:
    """How much of a pixel's colour comes from its mirror (smooth weights).

    A pixel is *bad* in the input view when it is foreshortened: cos(angle between its normal
    and the direction to the input camera) below `hi`, fully bad below `lo` (back-facing); or
    when `occlusion` is on and it lies more than `occlusion_tol` mm behind the nearest surface
    the input camera sees there (fully bad at twice that). It takes its mirror's colour with
    weight max(0, bad(pixel) - bad(mirror)) * keep (keep = 0 on and near the eye regions), so
    a pixel and its mirror that are seen equally well (a frontal photo) keep their colours.
    """

    lo: float = 0.0
    hi: float = 0.3
    occlusion: bool = True
    occlusion_tol: float = 15.0


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) * (1.0 / max(e1 - e0, 1e-6)), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _facing(sym, C: np.ndarray) -> np.ndarray:
    """float32 (N,) cos of the angle between each point's normal and its direction to the
    camera centre C (3,)."""
    C = np.asarray(C, np.float32)
    d2 = sym.P @ (-2.0 * C)
    d2 += sym.PP
    d2 += float(C @ C)
    np.maximum(d2, 1e-6, out=d2)
    cos = sym.n @ C
    cos -= sym.nP
    cos /= np.sqrt(d2, out=d2)
    return cos


def _hidden_depth(sym: Symmetry, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mm by which each point of `sym.P` and of its mirror lies behind the depth buffer of the
    occluders in the input view of camera M (3, 4); <= 0 means seen."""
    # grid frame: the projected 3D box of the occluders, folded into the camera matrix so one
    # cv2.transform gives cell coordinates directly (no per-point numpy arithmetic)
    qb = cv2.convertPointsFromHomogeneous(cv2.transform(sym.occluder_box, M)).reshape(-1, 2)
    lo, hi = qb.min(0), qb.max(0)
    inv = sym.grid / max(float((hi - lo).max()), 1e-6)
    A = np.array([[inv, 0, -lo[0] * inv], [0, inv, -lo[1] * inv], [0, 0, 1.0]], np.float32)
    Mg = A @ M
    g = sym.grid + 1
    q = cv2.transform(sym.occluders, Mg)
    c = cv2.convertPointsFromHomogeneous(q).reshape(-1, 2).astype(np.int32)
    zbuf = np.full(g * g, np.inf, np.float32)
    np.minimum.at(zbuf, c[:, 1] * g + c[:, 0], q[:, 0, 2])
    zb = zbuf.reshape(g, g)
    occupied = np.isfinite(zb).astype(np.uint8)
    zb[occupied == 0] = 1e9
    # cells the splats missed inside the surface take their neighbours' nearest depth; a
    # closing (not a dilation) of the occupied cells, so the silhouette does not grow
    holes = cv2.morphologyEx(occupied, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > occupied
    if holes.any():
        zb = np.where(holes, cv2.erode(zb, np.ones((3, 3), np.uint8)), zb)
    # hidden only if the whole 3x3 neighbourhood is nearer: a cell on the silhouette holds
    # both the occluder's edge and what is seen just beside it
    zb = cv2.dilate(zb, np.ones((3, 3), np.uint8))
    qp = cv2.transform(sym.both, Mg)  # the points and their mirrors in one pass
    cp = cv2.convertPointsFromHomogeneous(qp)
    cp -= np.float32(0.5)  # nearest-neighbour remap rounds; the splat above truncated
    # look the cells up with a nearest remap (4x cheaper than numpy indexing) on rows of
    # BOTH_ROW points; cells outside the grid read the border value "nothing hides here"
    z = cv2.remap(zb, cp.reshape(-1, BOTH_ROW, 2), None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=1e9)
    n = len(sym.P)
    d = qp[:2 * n, 0, 2] - z.reshape(-1)[:2 * n]
    return d[:n], d[n:]


def symmetry_native_available() -> bool:
    """Whether facesynth's C soft-symmetry passes (facesynth._kernels, any CPU) are built."""
    return _kernel is not None and hasattr(_kernel, "mirror_blend")


def symmetry_weights(sym: Symmetry, cam_center: np.ndarray, params: SymmetryParams,
                     M: np.ndarray | None = None, native: bool | None = None) -> np.ndarray:
    """float32 (N,) weight of the mirrored colour for each of `sym.idx` (0 = own colour).

    Args:
        cam_center: float (3,) input camera centre, model frame (mm).
        M: float (3, 4) input camera matrix (needed for `params.occlusion`).
        native: the C pass (one loop instead of ~25 numpy passes; equal to float rounding);
            None = when built.
    """
    C = np.asarray(cam_center, np.float32).reshape(3)
    dp = dm = None
    if params.occlusion and M is not None:
        dp, dm = _hidden_depth(sym, np.asarray(M, np.float32))
    if native is None:
        native = symmetry_native_available()
    if native:
        w = np.empty(len(sym.P), np.float32)
        _kernel.symmetry_weights(sym.P, sym.n, sym.PP, sym.nP, sym.keep, float(C[0]), float(C[1]), float(C[2]),
                                 params.lo, params.hi, dp, dm, params.occlusion_tol, w)
        return w
    bad_p = 1.0 - _smoothstep(params.lo, params.hi, _facing(sym, C))
    bad_m = 1.0 - _smoothstep(params.lo, params.hi, _facing(sym, C * np.array([-1, 1, 1], np.float32)))
    if dp is not None:
        tol = params.occlusion_tol
        bad_p = np.maximum(bad_p, _smoothstep(tol, 2 * tol, dp))
        bad_m = np.maximum(bad_m, _smoothstep(tol, 2 * tol, dm))
    # take the mirror's colour only as far as the mirror is seen better than the pixel itself
    return np.clip(bad_p - bad_m, 0.0, 1.0) * sym.keep


def soft_symmetry(view: np.ndarray, cam_center: np.ndarray, sym: Symmetry, params: SymmetryParams,
                  face_only: bool = False, M: np.ndarray | None = None, kernel: str = "auto") -> np.ndarray:
    """Blend self-occluded / foreshortened pixels with their mirror's colour, in place.

    The weights (`symmetry_weights`, on the half-resolution sample) are upsampled, smoothed
    over a few pixels (the occlusion test works on a coarse depth buffer) and multiplied by
    `sym.keep_map`, which is exactly 0 on the eye regions: eye-mask pixels are never changed.

    Args:
        view: uint8 (H, W, 3) rendered view (modified and returned).
        cam_center: float (3,) input camera centre, model frame (mm).
        sym: the table's `Symmetry`. params: weights.
        face_only: only face pixels whose mirror is a face pixel may change (``face`` context).
        M: float (3, 4) input camera matrix K^I [R | t] (for the occlusion test).
        kernel: ``auto`` = facesynth's C passes when built (the same views to within one grey
            level), ``opencv`` = numpy and OpenCV.
    """
    H, W = view.shape[:2]
    native = kernel == "auto" and symmetry_native_available()
    w = symmetry_weights(sym, cam_center, params, M, native=native)
    on = w > 1.0 / 512
    if not on.any():
        return view
    small = np.zeros(sym.small[0] * sym.small[1], np.float32)
    small[sym.idx] = np.where(on, w, 0)  # weights below 1/512 would not change a uint8 pixel
    wmap = cv2.resize(small.reshape(sym.small), (W, H), interpolation=cv2.INTER_LINEAR)
    # only the box around the weighted pixels changes (often a small part of the view): the
    # upsampling spreads a cell by < 1 cell, the 5x5 blur by 2 px, so a margin of 2 cells + 2 px
    # of zeros makes the blur inside the box exact
    cells = sym.idx[on]
    st, W2 = SYMMETRY_STRIDE, sym.small[1]
    m = 2 * st + 2
    y0, y1 = max(0, int(cells.min() // W2) * st - m), min(H, int(cells.max() // W2) * st + m + 1)
    x0, x1 = max(0, int((cells % W2).min()) * st - m), min(W, int((cells % W2).max()) * st + m + 1)
    box = (slice(y0, y1), slice(x0, x1))
    wmap = cv2.GaussianBlur(wmap[box], (5, 5), 1.2)
    keep_map = sym.keep_map_face if face_only else sym.keep_map
    if native and view.flags.c_contiguous:
        _kernel.mirror_blend(view, H, W, y0, y1, x0, x1, wmap, keep_map, sym.mirror_xy)
        return view
    wmap *= keep_map[box]
    mirrored = cv2.remap(view, sym.mirror_xy[box], None, cv2.INTER_NEAREST)
    # (view * (1 - w) + mirrored * w) / 1: exactly `view` where w == 0 (the eyes)
    view[box] = cv2.blendLinear(view[box], mirrored, 1.0 - wmap, wmap)
    return view


# --------------------------------------------------------------------------- other views

def similarity_transform(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (rotation, uniform scale, translation; no reflection).

    Args: src, dst: float (N, 2) corresponding points. Returns float64 (2, 3) A with
    dst ~ A @ [x, y, 1].
    """
    s = np.asarray(src, np.float64)
    d = np.asarray(dst, np.float64)
    ms, md = s.mean(0), d.mean(0)
    s0, d0 = s - ms, d - md
    n = float((s0 * s0).sum())
    if n <= 0:
        raise ValueError("degenerate points for a similarity transform")
    a = float((s0 * d0).sum()) / n
    b = float((s0[:, 0] * d0[:, 1] - s0[:, 1] * d0[:, 0]).sum()) / n
    A = np.array([[a, -b], [b, a]])
    return np.hstack([A, (md - A @ ms)[:, None]])


def reference_points(size: int, scale: float = 1.0, layout: np.ndarray = ibug.REFERENCE_LAYOUT) -> np.ndarray:
    """float64 (68, 2): the reference layout in pixels of a `size` x `size` aligned image,
    zoomed by `scale` about the image centre (scale > 1: tighter crop)."""
    L = (np.asarray(layout, np.float64) - 0.5) * scale + 0.5
    return L * size - 0.5


def align_inplane(source: Source, landmarks2d: np.ndarray, size: int = 224, scale: float = 1.0,
                  interpolation: str = "cubic", points=ibug.INNER_FACE,
                  layout: np.ndarray = ibug.REFERENCE_LAYOUT, kernel: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """In-plane aligned view: similarity transform of the landmarks to the reference layout.

    Args:
        source: the prepared input; landmarks2d: float (68, 2) in the original image's pixels.
        size: output side (px); scale: zoom of the layout (see `reference_points`).
        points: landmark indices used for the fit (default: all but the pose-dependent jaw).
        kernel: as in `render_view` (the aligned view is a warp of a pixel grid).
    Returns:
        (uint8 (size, size, 3) image, float64 (2, 3) transform original image -> output).
    """
    ref = reference_points(size, scale, layout)
    L = np.asarray(landmarks2d, np.float64)
    ok = np.asarray(points)[np.isfinite(L[points]).all(1)]
    A = similarity_transform(L[ok], ref[ok])
    # where the output's corners come from: an affine map's samples are inside their hull
    Ai = cv2.invertAffineTransform(A)
    if _use_kernel(kernel, interpolation, source):
        # output pixel (x, y, 0) -> photo pixel Ai [x y 1]: a 3x4 matrix whose z column is 0
        M = np.zeros((3, 4))
        M[:2, [0, 1, 3]] = Ai
        M[2, 3] = 1.0
        return sample_cubic(source, _pixel_points(size), M), A
    corners = np.array([[-1, -1, 1], [size, -1, 1], [-1, size, 1], [size, size, 1]], np.float64) @ Ai.T
    if source.inside(corners.min(0), corners.max(0)):
        res = cv2.warpAffine(source.base, A, (size, size), flags=INTERPOLATIONS[interpolation],
                             borderMode=cv2.BORDER_REPLICATE)
    else:
        Ap = A.copy()
        Ap[:, 2] -= A[:, :2] @ np.array([source.pad, source.pad], np.float64)  # from the padded frame
        res = cv2.warpAffine(source.image, Ap, (size, size), flags=INTERPOLATIONS[interpolation],
                             borderMode=source.border, borderValue=source.border_value)
    return _to_uint8(res), A


@functools.lru_cache(maxsize=4)
def _pixel_points(size: int) -> np.ndarray:
    """float32 (3, size, size) planes x, y, 0 of every pixel of a size x size image (read-only)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    g = np.ascontiguousarray(np.stack([xx, yy, np.zeros_like(xx)]))
    g.flags.writeable = False
    return g


def finish_view(img: np.ndarray, size: int | None = None, crop: float = 1.0) -> np.ndarray:
    """Keep the central `crop` fraction of a view and resize it to `size` x `size` px
    (None: keep the size). Area interpolation when shrinking, cubic when enlarging."""
    h, w = img.shape[:2]
    if crop < 1.0:
        ch, cw = max(1, int(round(h * crop))), max(1, int(round(w * crop)))
        y0, x0 = (h - ch) // 2, (w - cw) // 2
        img = img[y0:y0 + ch, x0:x0 + cw]
        h, w = ch, cw
    if size is not None and (h, w) != (size, size):
        inter = cv2.INTER_AREA if size < max(h, w) else cv2.INTER_CUBIC
        img = cv2.resize(img, (size, size), interpolation=inter)
    return np.ascontiguousarray(img)


def contact_sheet(rows: list[list[np.ndarray]], labels: list[list[str]] | None = None,
                  cell: int = 160, gap: int = 4) -> np.ndarray:
    """uint8 BGR image with one row per item, each image scaled to `cell` px height and
    labelled below (e.g. input | aligned | each view)."""
    label_h = 16 if labels else 0
    scaled_rows = []
    for r in rows:
        scaled_rows.append([cv2.resize(im, (max(1, round(im.shape[1] * cell / im.shape[0])), cell),
                                       interpolation=cv2.INTER_AREA if im.shape[0] > cell else cv2.INTER_CUBIC)
                            for im in r])
    width = max(sum(im.shape[1] + gap for im in r) + gap for r in scaled_rows) if scaled_rows else cell
    height = len(rows) * (cell + label_h + gap) + gap
    sheet = np.full((height, width, 3), 255, np.uint8)
    y = gap
    for ri, r in enumerate(scaled_rows):
        x = gap
        for ci, im in enumerate(r):
            sheet[y:y + cell, x:x + im.shape[1]] = im
            if labels:
                text = labels[ri][ci] if ci < len(labels[ri]) else ""
                cv2.putText(sheet, text[:max(4, im.shape[1] // 7)], (x + 2, y + cell + 12),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
            x += im.shape[1] + gap
        y += cell + label_h + gap
    return sheet
