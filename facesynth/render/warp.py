"""One view of the render (paper Sec. IV-B, Eq. 1-2): the prepared table's 3D points projected
with the input camera M = K^I [R | t] and the photo sampled there, as one 2D warp.

Cubic views go through facesynth's fused C kernel where it is built (`sample_cubic`: projection
and sampling in one pass); ``kernel: opencv`` and linear views use cv2.transform + one
cv2.remap on H x W maps. Soft symmetry and destreak then touch up the view (`render_view`).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from . import native
from .beyond_jaw import beyond_jaw_inplace
from .context_mirror import context_mirror_inplace
from .destreak import contour_blur_inplace, destreak_inplace, smooth_stretched_rows_inplace
from .hair_reach import HairReach, hair_reach_inplace
from .jaw_side import JawChoice, jaw_side_inplace
from .occlusion import occlusion_fill_inplace, sample_photo
from .pixels import check_view, put_pixels, take_pixels
from .prepared import PreparedTable, Warp
from .source import Source
from .symmetry import soft_symmetry_inplace

INTERPOLATIONS = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR}
# fills whose beyond-the-pad border is a clamp (what the fused kernel does)
_KERNEL_FILLS = ("extend", "smooth", "replicate", "constant")


def project_table(warp: Warp, M: np.ndarray) -> np.ndarray:
    """Project a warp's 3D points with a 3x4 matrix (Eq. 2) into remap maps.

    cv2.transform applies the 3x4 matrix to the 3-vectors as [x y z 1] (the homogeneous 1 is
    implicit, so U needs no fourth channel); the division is one C++ pass too.
    Returns float32 (h, w, 2) pixel coordinates (x, y) in the frame M maps to.
    """
    h, w = warp.U.shape[:2]
    q = cv2.transform(warp.U, M)
    return cv2.convertPointsFromHomogeneous(q.reshape(-1, 3)).reshape(h, w, 2)


def sampling_maps(source: Source, warp: Warp, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, tuple]:
    """(image, maps, border mode, border colour) to remap with: the warp's points projected with
    the (3, 4) M (`project_table`, in the photo's pixels), on the photo itself when every sample
    is inside it, else shifted into the padded copy."""
    maps = project_table(warp, M)
    # one SIMD min/max over x and y together (10x cheaper than per-axis reductions): exact for
    # square photos, conservative otherwise (the padded copy is used a little more often)
    gmin, gmax = cv2.minMaxLoc(maps.reshape(maps.shape[0], -1))[:2]
    side = min(source.width, source.height)
    if gmin >= 1 and gmax <= side - 3:
        return source.base, maps, cv2.BORDER_REPLICATE, (0.0, 0.0, 0.0)
    maps += np.float32(source.pad)  # the maps made above, shifted in place
    return source.image, maps, source.border, source.border_value


def uses_fused_sampler(kernel: str, interpolation: str, source: Source) -> bool:
    """Whether a view of `source` with these settings is sampled by the fused C kernel."""
    return (native.use(kernel, "sampling") and interpolation == "cubic" and source.fill in _KERNEL_FILLS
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
    done = native.cubic(U, M, base, None, 0, 0, out)
    if done < n:
        native.cubic(U, M, base, source.image4, source.pad, done, out)
    return out


def sample_points(source: Source, points: np.ndarray, planar: np.ndarray, M: np.ndarray, interpolation: str = "cubic",
                  kernel: str = "auto") -> np.ndarray:
    """uint8 (N, 3) the photo at float32 (N, 3) points (mm; `planar`: the same as (3, 1, N)) seen
    by M (3, 4), by the views' own sampler (a few pixels a view resampled: the jaw's skin, the
    temples' reach)."""
    if uses_fused_sampler(kernel, interpolation, source):  # projection and sampling in one pass
        return sample_cubic(source, planar, M).reshape(-1, 3)
    q = cv2.transform(points.reshape(-1, 1, 3), np.asarray(M, np.float64)).reshape(-1, 3)
    return sample_photo(source, q[:, :2] / np.maximum(q[:, 2:3], np.float32(1e-6)), interpolation, kernel)


def resample_pixels(view: np.ndarray, idx: np.ndarray, source: Source, points: np.ndarray, planar: np.ndarray,
                    M: np.ndarray, interpolation: str = "cubic", kernel: str = "auto",
                    mix: np.ndarray | None = None) -> None:
    """Resample the pixels int64 (N,) `idx` (flat) of a uint8 (H, W, 3) view in place: the photo
    at float32 (N, 3) points (mm; `planar`: the same as (3, 1, N)) seen by M (3, 4), as
    `sample_points`; with `mix` (float32 (2, N): keep, take), each pixel becomes keep * pixel +
    take * sample instead (rounded; within one grey level of the two samplers alike). The fused
    sampler writes them straight into the view."""
    check_view(view, "resample_pixels")
    if mix is not None:
        mix = np.ascontiguousarray(mix, np.float32)
    if uses_fused_sampler(kernel, interpolation, source):
        flat = view.reshape(-1, 3)
        U = np.ascontiguousarray(planar, np.float32)
        M = np.ascontiguousarray(M, np.float64)
        at = np.ascontiguousarray(idx, np.int64)
        done = native.cubic(U, M, source.base4, None, 0, 0, flat, at, mix)
        if done < len(at):
            native.cubic(U, M, source.base4, source.image4, source.pad, done, flat, at, mix)
        return
    sample = sample_points(source, points, planar, M, interpolation, kernel)
    if mix is not None:
        v = take_pixels(view, idx).astype(np.float32)
        v *= mix[0][:, None]
        v += sample * mix[1][:, None]
        v += np.float32(0.5)  # round half up; the fused sampler rounds half to even
        sample = np.clip(v, 0, 255).astype(np.uint8)
    put_pixels(view, idx, sample)


def to_uint8(img: np.ndarray) -> np.ndarray:
    """uint8 of a sampler's float32 result, rounded and saturated; clips `img` itself on the way
    (callers pass a result they just made)."""
    if img.dtype == np.uint8:
        return img
    # cubic ringing below 0 -> 0 in place, then round and saturate (> 255 -> 255) in one pass
    cv2.threshold(img, 0.0, 0.0, cv2.THRESH_TOZERO, dst=img)
    return cv2.convertScaleAbs(img)


def render_view(source: Source, cam_P: np.ndarray, table: PreparedTable, context: str = "head+background",
                interpolation: str = "cubic", background=(0, 0, 0), symmetry=None,
                cam_center: np.ndarray | None = None, destreak_params=None, kernel: str = "auto",
                occlusion_grow: float | None = None, landmarks: np.ndarray | None = None,
                photo_yaw: float | None = None, contour_blur: bool = False,
                jaw_side: JawChoice | str | None = None, hair_reach: HairReach | str | None = None,
                jaw_source: Source | None = None, stretch_smooth: float | None = None,
                context_mirror_yaw: float | None = None) -> np.ndarray:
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
            pixels (head+background context) and stretched face pixels (`face_stretch`, either
            context); needs `cam_center` and a prepared `grazing`.
        kernel: ``auto`` samples cubic views with the fused kernel (`sample_cubic`) when it is
            built and the CPU has AVX2/FMA (AVX-512 used where present), and the C soft-symmetry
            passes; ``opencv`` always uses cv2.transform + cv2.remap (and numpy/OpenCV for the
            symmetry). Both give the same view to within one grey level.
        occlusion_grow: None, or resample the background pixels the head hides in the photo from
            beside the head (`occlusion`; head+background context, needs a prepared
            `occlusion`; needs `photo_yaw`), the silhouettes grown by this fraction of the head's
            size.
        landmarks: float (68, 2) the photo's landmarks (px), for the occlusion fill (their hull
            joins the head's silhouette, and the lower jaw's, moved down, the neck's).
        photo_yaw: the input camera's viewing yaw (degrees, `camera.viewing_yaw`), for the
            occlusion fill (a view turned further round than the photo uncovers nothing).
        contour_blur: fade the background beside the head into the blurred view
            (`destreak.Contour`: band and blur width as prepared; head+background context,
            needs a prepared `contour`).
        jaw_side: None, or the photo's `JawChoice` (a mode, ``auto`` or ``skin``: this view's own):
            hair or skin behind the jaw of a turned view, chosen by the photo
            (`jaw_side.jaw_side_inplace`; head+background context, needs a prepared `jaw_side`).
        hair_reach: None, or the photo's `HairReach` (``auto``: this view's own): the side of the
            head sampled only as far out as the photo's hair beside the temples reaches
            (`hair_reach.hair_reach_inplace`; head+background context, needs a prepared `hair_reach`).
        jaw_source: None, or the photo retouched beyond the person's jaw line (`beyond_jaw.JawPhoto`):
            the revealed cheek of a turned view samples it (`beyond_jaw.beyond_jaw_inplace`;
            head+background context, needs a prepared `beyond_jaw`).
        stretch_smooth: None, or smooth across the rows the face pixels this view shows stretched
            along the row more than this many times as much as down the column
            (`destreak.smooth_stretched_rows_inplace`; needs a prepared `row_stretch`).
        context_mirror_yaw: None, or the photo's viewing yaw (degrees): the head and background on the
            side of a frontal view away from the photo's camera take their mirror image
            (`context_mirror.context_mirror_inplace`; head+background context, needs a prepared
            `context_mirror` and `cam_center`).
    Returns:
        uint8 (H, W, 3) BGR view.
    """
    warp = table.warps.get(context)
    H, W = table.size
    if warp is None:
        return np.full((H, W, 3), background, np.uint8)
    if uses_fused_sampler(kernel, interpolation, source):
        res = sample_cubic(source, warp.planar, cam_P)
    else:
        img, maps, border, value = sampling_maps(source, warp, np.asarray(cam_P, np.float32))
        res = cv2.remap(img, maps, None, INTERPOLATIONS[interpolation], borderMode=border, borderValue=value)
        res = to_uint8(res)
    if occlusion_grow is not None and table.occlusion is not None and context == "head+background":
        if photo_yaw is None:
            raise ValueError("render_view: the occlusion fill (occlusion_grow) needs photo_yaw, the input "
                             "camera's viewing yaw")
        occlusion_fill_inplace(res, source, table.occlusion, cam_P, photo_yaw, occlusion_grow, landmarks,
                               interpolation, kernel)
    if warp.hole is not None:
        cv2.copyTo(np.full_like(res, background), warp.hole, res)  # in place, C++ masked copy
    y0, y1, x0, x1 = warp.box
    if (y0, y1, x0, x1) == (0, H, 0, W):
        out = res
    else:
        out = np.empty((H, W, 3), np.uint8)
        out[:] = background
        out[y0:y1, x0:x1] = res
    if jaw_source is not None and table.beyond_jaw is not None and context == "head+background":
        beyond_jaw_inplace(out, jaw_source, table.beyond_jaw, cam_P, interpolation, kernel)  # the face's own
        # samples: before the side of the head's choices, which read the view
    if hair_reach is not None and table.hair_reach is not None and context == "head+background":
        hair_reach_inplace(out, source, table.hair_reach, cam_P, hair_reach, interpolation, kernel)  # before the
        # jaw's choice, which reads the temples' hair
    if jaw_side is not None and table.jaw_side is not None and context == "head+background":
        jaw_side_inplace(out, source, table.jaw_side, cam_P, jaw_side, interpolation, kernel, skin_source=jaw_source)
    if stretch_smooth is not None and table.row_stretch is not None:  # the face's own samples, laid
        smooth_stretched_rows_inplace(out, table.row_stretch, cam_P, stretch_smooth, kernel)  # by the steps above
    if destreak_params is not None and table.grazing is not None and (
            context == "head+background" or destreak_params.face_stretch is not None):
        if context != "head+background":  # the face alone: its own smoothing only
            destreak_params = replace(destreak_params, context=False)
        destreak_inplace(out, cam_center, table.grazing, destreak_params)
    if contour_blur and table.contour is not None and context == "head+background":
        contour_blur_inplace(out, table.contour)
    if symmetry is not None and table.symmetry is not None:
        soft_symmetry_inplace(out, cam_center, table.symmetry, symmetry, face_only=context == "face", M=cam_P,
                              kernel=kernel)
    if context_mirror_yaw is not None and table.context_mirror is not None and context == "head+background":
        context_mirror_inplace(out, table.context_mirror, cam_center, context_mirror_yaw)  # after soft
        # symmetry: the near side as it ends
    return out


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


def finish_points(points: np.ndarray, shape: tuple[int, int], size: int | None = None,
                  crop: float = 1.0) -> np.ndarray:
    """Where `finish_view` puts points of a view of `shape` (H, W): float (N, 2) pixel (x, y),
    pixel centres at integers -> float32 (N, 2) in the finished view (NaN stays NaN)."""
    h, w = shape[:2]
    p = np.asarray(points, np.float64).copy()
    if crop < 1.0:
        ch, cw = max(1, int(round(h * crop))), max(1, int(round(w * crop)))
        p -= ((w - cw) // 2, (h - ch) // 2)
        h, w = ch, cw
    if size is not None and (h, w) != (size, size):
        p = (p + 0.5) * (size / w, size / h) - 0.5
    return p.astype(np.float32)
