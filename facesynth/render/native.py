"""facesynth's optional C kernels behind one switch; the only module that imports `_kernels`.

Every render function with a C path takes ``kernel`` (``render.kernel`` in the config):
``"auto"`` runs the C kernel where it is built for this CPU, ``"opencv"`` always the
numpy/OpenCV path. Both give the same results to within one grey level (bit-identical where a
function says so). `available(part)` says whether a part is built here, `use(kernel, part)`
whether a call runs it. The wrappers below are the C calling convention (buffers and their
shapes) in one place.

Parts: ``sampling`` (the fused project-and-sample cubic kernel, x86-64 with AVX2 + FMA, with an
AVX-512 variant where the CPU has it), ``pose`` (Levenberg-Marquardt pose refinement),
``symmetry`` (soft-symmetry weights and mirror blend), ``prep`` (black-border mask, block
means, out-of-image pad), ``occlusion`` (depth splat, reflection offsets and background lookup
of the occlusion fill), ``reach`` (the crown's layout of `hair_reach`), ``rows`` (the stretched
rows' smoothing of `destreak.smooth_stretched_rows_inplace`). Sources:
``facesynth/render/kernels/`` (one per part), built by setup.py.
"""

from __future__ import annotations

import numpy as np

try:  # built by setup.py where a C compiler is found; optional
    from . import _kernels as _lib
except ImportError:  # pragma: no cover - depends on the build
    _lib = None

KERNELS = ("auto", "opencv")
PARTS = ("sampling", "pose", "symmetry", "prep", "occlusion", "reach", "rows")
SAMPLER_ISAS = {1: "avx2", 2: "avx512"}  # the sampler's variants (bit-identical results)
# The variant `cubic` runs: 0 = the best this CPU has. The render's one process-wide switch, for
# tests and benchmarks that pin each variant in turn; the render itself never changes it.
sampler_isa = 0


def available(part: str) -> bool:
    """Whether the C kernel of `part` (one of PARTS) is built and runs on this CPU."""
    if part not in PARTS:
        raise ValueError(f"part must be one of {PARTS}, got {part!r}")
    if _lib is None:
        return False
    return bool(_lib.AVAILABLE) if part == "sampling" else True


def use(kernel: str, part: str) -> bool:
    """Whether a call with this `kernel` setting runs the C kernel of `part`."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    return kernel == "auto" and available(part)


def sampler_isas() -> list[str]:
    """The sampler's variants this CPU runs, slowest first (``[]`` without the sampler)."""
    if not available("sampling"):
        return []
    return [name for level, name in SAMPLER_ISAS.items() if level <= int(_lib.ISA_LEVEL)]


# --------------------------------------------------------------------------- the calls

def cubic(U: np.ndarray, M: np.ndarray, base: np.ndarray, padded: np.ndarray | None, pad: int, start: int,
          out: np.ndarray, at: np.ndarray | None = None, mix: np.ndarray | None = None) -> int:
    """Project float32 planar points U (3, n) with the float64 (3, 4) M and write their cubic
    samples of the uint8 BGRA photo `base` (H, W, 4) into `out` (uint8 (n, 3)), from point
    `start` on; with `at` (int64 (n,)), point i's sample goes to pixel at[i] of `out` (uint8 (m, 3),
    e.g. a whole view: the scatter costs nothing beyond the writes; IndexError outside it); with
    `mix` (float32 (2, n): keep, take), each pixel becomes keep * pixel + take * sample.
    Footprints leaving the photo read `padded` (the photo padded by `pad` px, BGRA); with `padded`
    None the call stops there. Returns the index of the first point not written."""
    H, W = base.shape[:2]
    if padded is None:
        return _lib.cubic(U, M, base, H, W, None, 0, 0, 0, start, out, sampler_isa, at, mix)
    return _lib.cubic(U, M, base, H, W, padded, padded.shape[0], padded.shape[1], pad, start, out, sampler_isa, at,
                      mix)


def refine_pose(X: np.ndarray, x: np.ndarray, k: np.ndarray, R: np.ndarray, t: np.ndarray, iterations: int,
                eps: float) -> float:
    """LM refinement of R (float64 (3, 3), C order) and t (float64 (3,)), both updated in place,
    on float64 points X (n, 3) and pixels x (n, 2) with intrinsics k = (fx, fy, cx, cy); returns
    the mean reprojection error (pixels) of the result."""
    return _lib.refine_pose(X, x, k, R, t, int(iterations), eps)[1]


def symmetry_weights(P: np.ndarray, n: np.ndarray, PP: np.ndarray, nP: np.ndarray, keep: np.ndarray, C: np.ndarray,
                     lo: float, hi: float, dp: np.ndarray | None, dm: np.ndarray | None, tol: float) -> np.ndarray:
    """float32 (N,) mirror weight of each point (see symmetry.symmetry_weights)."""
    w = np.empty(len(P), np.float32)
    _lib.symmetry_weights(P, n, PP, nP, keep, float(C[0]), float(C[1]), float(C[2]), lo, hi, dp, dm, tol, w)
    return w


def mirror_blend(view: np.ndarray, box: tuple[int, int, int, int], wmap: np.ndarray, keep_map: np.ndarray,
                 mirror_xy: np.ndarray) -> None:
    """Writes into the uint8 (H, W, 3) C-contiguous `view`: over box (y0, y1, x0, x1), each pixel
    with weight wmap * keep_map > 0 blends in its mirror pixel's colour."""
    H, W = view.shape[:2]
    _lib.mirror_blend(view, H, W, *box, wmap, keep_map, mirror_xy)


def black_border_mask(image: np.ndarray, threshold: int, weak: int, reach: int, frame: int,
                      grow: int) -> np.ndarray | None:
    """uint8 (H, W) 0/1 mask of the near-black wedges of a uint8 BGR image, or None."""
    h, w = image.shape[:2]
    out = np.empty((h, w), np.uint8)
    found = _lib.black_border_mask(np.ascontiguousarray(image), h, w, int(threshold), int(weak), int(reach), frame,
                                   int(grow), out)
    return out if found else None


def shrink_area(img: np.ndarray, k: int) -> np.ndarray:
    """uint8 (h // k, w // k[, c]): the means of the k x k blocks of a uint8 image."""
    h, w = img.shape[:2]
    c = img.shape[2] if img.ndim == 3 else 1
    out = np.empty((h // k, w // k) + img.shape[2:], np.uint8)
    _lib.shrink_area(np.ascontiguousarray(img), h, w, c, k, out)
    return out


def smooth_pad(photo4: np.ndarray, loop: np.ndarray | None, far: np.ndarray, p: int, f: int,
               mirror: bool = False, raw: int = 1) -> np.ndarray:
    """uint8 BGRA (h + 2p, w + 2p, 4): the BGRA photo (h, w, 4) at (p, p), its mirror (`mirror`)
    or its border pixels carried out, giving way over `raw` px to `loop`'s (uint8 (2 (h + w) - 4,
    4): the border smoothed along it, clockwise from the top-left corner; None: the raw border alone),
    fading over f px into `far` (uint8 BGR, the blurred small copy) scaled up, and that beyond."""
    h, w = photo4.shape[:2]
    out = np.empty((h + 2 * p, w + 2 * p, 4), np.uint8)
    loop = np.zeros((0, 4), np.uint8) if loop is None or mirror else np.ascontiguousarray(loop, np.uint8)
    _lib.smooth_pad(photo4, loop, h, w, far, far.shape[0], far.shape[1], p, f, int(mirror), int(raw), out)
    return out


def depth_splat(points: np.ndarray, M: np.ndarray, g: int) -> np.ndarray:
    """float32 (g, g) the nearest depth per cell of float32 (m, 1, 3) points projected with the
    (3, 4) M into cell coordinates (inf where none lands)."""
    zb = np.full((g, g), np.inf, np.float32)
    _lib.depth_splat(np.ascontiguousarray(points, np.float32), np.ascontiguousarray(M, np.float64), g, zb)
    return zb


def reflect_offsets(bad: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """float32 (g, g, 2) per `inside` cell the offset to its reflection across the nearest cell
    that is not `bad` (both bool (g, g)); 0 elsewhere (see occlusion.fill_offsets)."""
    g = bad.shape[0]
    off = np.zeros((g, g, 2), np.float32)
    _lib.reflect_offsets(np.ascontiguousarray(bad, np.uint8), np.ascontiguousarray(inside, np.uint8), g, off)
    return off


def occlusion_lookup(points: np.ndarray, idx: np.ndarray, Mg: np.ndarray, M: np.ndarray, zg: np.ndarray,
                     off: np.ndarray, px_per_cell: float, tol: float, sd: np.ndarray, gap: np.ndarray,
                     gap_cells: float, slack: float) -> tuple[np.ndarray, np.ndarray, int]:
    """(sel int32 (k,) into idx, xy float32 (k, 2), hidden count) of the background points
    float32 points.reshape(-1, 3)[idx] (see occlusion.hidden_samples)."""
    n = len(idx)
    sel = np.empty(n, np.int32)
    xy = np.empty((n, 2), np.float32)
    k, hidden = _lib.occlusion_lookup(np.ascontiguousarray(points, np.float32), np.ascontiguousarray(idx, np.int32),
                                      np.ascontiguousarray(Mg, np.float64),
                                      np.ascontiguousarray(M, np.float64), np.ascontiguousarray(zg, np.float32),
                                      np.ascontiguousarray(off, np.float32), zg.shape[0], float(px_per_cell),
                                      float(tol), np.ascontiguousarray(sd, np.float32),
                                      np.ascontiguousarray(gap, np.uint8), float(gap_cells), float(slack), sel, xy)
    return sel[:k], xy[:k], int(hidden)


def crown_move(planar: np.ndarray, limit: int, fraction: np.ndarray, inner: np.ndarray, ray0: np.ndarray,
               ray1: np.ndarray, ray_w: np.ndarray, out_way: np.ndarray, in_way: np.ndarray, reach: np.ndarray,
               idx: np.ndarray) -> tuple[int, np.ndarray]:
    """Move the n crown pixels' points, columns 0..n of the C-contiguous float32 planar (3, 1, L), in
    place, for the photo's `reach` per ray (see hair_reach._crown_shift); of columns 0..limit only
    the k that move are kept, packed to the front in order. Returns k and int64 (k,) their pixels
    (of `idx`, int64 (>= n,))."""
    if planar.dtype != np.float32 or not planar.flags.c_contiguous:
        raise ValueError("crown_move: planar must be C-contiguous float32")
    moved = np.empty(limit, np.int64)
    k = _lib.crown_move(planar, planar.shape[-1], int(limit), np.ascontiguousarray(fraction, np.float32),
                        np.ascontiguousarray(inner, np.float32), np.ascontiguousarray(ray0, np.int64),
                        np.ascontiguousarray(ray1, np.int64), np.ascontiguousarray(ray_w, np.float32),
                        np.ascontiguousarray(out_way, np.float32), np.ascontiguousarray(in_way, np.float32),
                        np.ascontiguousarray(reach, np.float32), np.ascontiguousarray(idx, np.int64), moved)
    return k, moved[:k]


def row_smooth(view: np.ndarray, planar: np.ndarray, M: np.ndarray, rows: np.ndarray, cols: np.ndarray,
               face: np.ndarray, taps: np.ndarray, threshold: float, box: tuple[int, int, int, int]) -> int:
    """Smooth across the rows, in the C-contiguous uint8 (H, W, 3) `view`, the candidate pixels
    (int32 `rows`, `cols` (n,), row-major order, inside `box` (y0, y1, x0, x1)) that the camera M (3, 4)
    shows stretched along the row (float32 `planar` (3, 3n): x, y, z of each one's point, then of
    the points along the row, then of those below), among the face pixels of uint8 `face` (H, W), by the float32
    Gaussian `taps` (2R + 1,). Returns the pixels changed."""
    if view.dtype != np.uint8 or not view.flags.c_contiguous or view.ndim != 3 or view.shape[2] != 3:
        raise ValueError("row_smooth: view must be a C-contiguous uint8 (H, W, 3) array")
    H, W = view.shape[:2]
    y0, y1, x0, x1 = box
    weights = np.empty(len(rows), np.float32)
    span = (y1 - y0) + len(taps) + 1  # the box's rows, the smoothing's reach, one row of sums
    scratch = np.empty(4 * (x1 - x0) * span, np.float32)
    return _lib.row_smooth(view, H, W, np.ascontiguousarray(planar, np.float32),
                           np.ascontiguousarray(M, np.float64), np.ascontiguousarray(rows, np.int32),
                           np.ascontiguousarray(cols, np.int32),
                           np.ascontiguousarray(face, np.uint8), np.ascontiguousarray(taps, np.float32),
                           float(threshold), weights, scratch)
