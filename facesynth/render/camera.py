"""Input camera of a face photo (paper Sec. III-B): fixed intrinsics K^I, pose by PnP, and the
fits the render needs per generic shape (`PoseFitter`) and after mirroring the photo (`mirrored`).

Conventions: OpenCV pinhole camera (x right, y down, z forward, pixel centres at integer
coordinates); 3D points in the model frame of the tables (mm, y up, face looking towards +z).
The pose angles of a camera are those of `rotation_from_angles`: yaw turns the camera about
the model's vertical axis, pitch about its horizontal axis, roll about the optical axis, in
degrees, so a table baked at (yaw, pitch, roll) has exactly that camera pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .. import ibug
from ..errors import ItemError
from . import native

# Frontal camera looking at the face: model (y up, face towards +z) -> OpenCV camera axes.
_R_FRONT = np.diag([1.0, -1.0, -1.0])

DEFAULT_FOCAL = 3.0  # x max(image width, height): measured on LFW (bench_render_quality.py --focal-sweep)
# The model point the baked views orbit and centre (`facesynth.bake.views.DEFAULT_CENTER`, mm; a
# test checks they agree): the head whose viewing direction `viewing_angles` measures.
HEAD_CENTER = (0.0, 6.0, -22.0)
# bad_pose_fit bound on the mean reprojection error / inter-ocular distance. LFW View 1 with dlib
# landmarks: median 0.045, p99 0.10, wide-open mouths (the generic shapes are neutral) up to
# 0.16; scrambled or inconsistent landmarks ~0.5-1.
DEFAULT_MAX_ERROR = 0.2


@dataclass
class Camera:
    """A pinhole camera seeing the model frame.

    Attributes:
        K: float64 (3, 3) intrinsics (pixels). R: float64 (3, 3), t: float64 (3,) extrinsics
            mapping model points (mm) to camera coordinates: X_cam = R X + t.
        yaw, pitch, roll: pose angles (degrees) of R, see `pose_angles`.
        error: mean reprojection error of the fitted landmarks / inter-ocular distance.
        n_points: landmarks used in the fit.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    error: float = 0.0
    n_points: int = 0

    @property
    def P(self) -> np.ndarray:
        """float64 (3, 4) projection matrix M = K [R | t]."""
        return self.K @ np.hstack([self.R, self.t.reshape(3, 1)])

    @property
    def center(self) -> np.ndarray:
        """float64 (3,) the camera centre in the model frame (mm)."""
        return -self.R.T @ self.t.reshape(3)

    def viewing_angles(self, center=HEAD_CENTER) -> tuple[float, float, float]:
        """(yaw, pitch, roll) degrees of the face as this camera sees it (`viewing_angles`)."""
        return viewing_angles(self.R, self.t, center)

    def viewing_yaw(self, center=HEAD_CENTER) -> float:
        """The yaw of `viewing_angles` alone (degrees)."""
        return viewing_yaw(self.R, self.t, center)

    def project(self, points: np.ndarray) -> np.ndarray:
        """float (N, 3) model points (mm) -> float64 (N, 2) pixel coordinates."""
        X = np.asarray(points, np.float64).reshape(-1, 3)
        q = X @ self.P[:, :3].T + self.P[:, 3]
        return q[:, :2] / q[:, 2:3]


def intrinsics(width: int, height: int, focal: float = DEFAULT_FOCAL, focal_px: float | None = None) -> np.ndarray:
    """K^I for an image of `width` x `height` pixels.

    Args:
        focal: focal length as a multiple of max(width, height) (3.0 ~ a 19 degree field of
            view across the longer side), used when `focal_px` is None.
        focal_px: absolute focal length in pixels.
    Returns:
        float64 (3, 3), principal point at the image centre ((w-1)/2, (h-1)/2).
    """
    f = float(focal_px) if focal_px else float(focal) * max(width, height)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rotation_from_angles(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Camera rotation (model -> OpenCV camera) of a pose in degrees.

    R = diag(1, -1, -1) Rz(roll) Rx(pitch) Ry(yaw): at (0, 0, 0) the camera looks at the face
    along -z; yaw rotates the head about its vertical (y) axis, then pitch about x, then roll
    about the optical axis.
    """
    y, p, r = np.radians([yaw, pitch, roll])
    return _R_FRONT @ _rz(r) @ _rx(p) @ _ry(y)


def turned_yaw(R: np.ndarray, degrees: float) -> np.ndarray:
    """The rotation `rotation_from_angles` gives for the same pitch and roll and `degrees` more yaw
    (R(yaw + d, pitch, roll) = R(yaw, pitch, roll) Ry(d): the yaw turns the model first)."""
    return np.asarray(R, np.float64) @ _ry(np.radians(degrees))


def pose_angles(R: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees of a rotation, the inverse of `rotation_from_angles`.

    Pitch is in [-90, 90]; yaw and roll in (-180, 180].
    """
    # A = _R_FRONT @ R (_R_FRONT = diag(1, -1, -1) is its own inverse); plain floats: this runs
    # several times per rendered image
    (a00, a01, _), (a10, a11, _), (a20, a21, a22) = np.asarray(R, np.float64).tolist()
    a10, a11, a20, a21, a22 = -a10, -a11, -a20, -a21, -a22
    pitch = math.degrees(math.asin(min(1.0, max(-1.0, a21))))
    yaw = math.degrees(math.atan2(-a20, a22))
    roll = math.degrees(math.atan2(-a01, a11))
    return yaw, pitch, roll


def fit_mask(landmarks2d: np.ndarray, landmarks3d: np.ndarray, visible: np.ndarray | None = None) -> np.ndarray:
    """bool (68,): landmarks usable for PnP — a fixed 3D point, finite 2D, and visible."""
    ok = np.isfinite(landmarks3d).all(1) & np.isfinite(landmarks2d).all(1)
    if visible is not None:
        ok &= np.asarray(visible, bool)
    return ok


def refine_pose(points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                kernel: str = "auto", iterations: int = 100) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt refinement of a pose on the squared reprojection error.

    Args:
        points3d: float (N, 3) model points (mm); points2d: float (N, 2) their pixels.
        K: (3, 3) intrinsics; R: (3, 3), t: (3,) the starting pose.
        kernel: ``auto`` = facesynth's C refinement where built (the objective of
            cv2.solvePnPRefineLM, without its per-call overhead), ``opencv`` = OpenCV's.
        iterations: at most this many LM steps (C); 0 = no refinement, only the error.
    Returns:
        (R, t, error): float64 (3, 3) and (3,), and the mean reprojection error (pixels).
    """
    X = np.ascontiguousarray(points3d, np.float64).reshape(-1, 3)
    x = np.ascontiguousarray(points2d, np.float64).reshape(-1, 2)
    if native.use(kernel, "pose"):
        R = np.array(R, np.float64, order="C")
        t = np.array(t, np.float64).reshape(3).copy()
        k = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float64)
        err = native.refine_pose(X, x, k, R, t, iterations, 1e-10)  # R, t refined in place
        return R, t, err
    K = np.asarray(K, np.float64)
    if iterations <= 0:
        R = np.asarray(R, np.float64)
        return R, np.asarray(t, np.float64).reshape(3), _mean_error(X, x, K, cv2.Rodrigues(R)[0], np.asarray(t, np.float64))
    rvec, tvec = cv2.solvePnPRefineLM(X.reshape(-1, 1, 3), x.reshape(-1, 1, 2), K, None,
                                      cv2.Rodrigues(np.asarray(R, np.float64))[0],
                                      np.asarray(t, np.float64).reshape(3, 1).copy())
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3), _mean_error(X, x, K, rvec, tvec)


def landmark_scale(landmarks2d: np.ndarray) -> float:
    """The length (pixels) reprojection errors are normalized by: the inter-ocular distance,
    floored at a quarter of the finite landmarks' bounding-box diagonal (near-profile faces,
    whose eye corners almost coincide, are not over-penalised)."""
    L2 = np.asarray(landmarks2d, np.float64)
    box = L2[np.isfinite(L2).all(1)]
    diag = math.dist(box.min(0).tolist(), box.max(0).tolist()) if len(box) else 0.0
    return max(ibug.interocular(L2), 0.25 * diag, 1e-6)


def _mean_error(X: np.ndarray, x: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> float:
    """Mean reprojection error (pixels) of points X (N, 3) against x (N, 2)."""
    proj = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, tvec.reshape(3, 1), K, None)[0].reshape(-1, 2)
    return float(np.linalg.norm(proj - x.reshape(-1, 2), axis=1).mean())


def _viewing_turn(R: np.ndarray, t: np.ndarray, center) -> tuple[tuple, tuple] | None:
    """(A, R) as nested float tuples, A the smallest rotation taking the direction from the
    camera centre to `center` onto the optical axis (Rodrigues); None when they coincide."""
    # plain floats: this runs for every rendered item and view
    Rm = tuple(tuple(row) for row in np.asarray(R, np.float64).tolist())
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = Rm
    cx, cy, cz = (float(v) for v in center)
    tx, ty, tz = np.asarray(t, np.float64).reshape(3).tolist()
    dx, dy, dz = r00 * cx + r01 * cy + r02 * cz + tx, r10 * cx + r11 * cy + r12 * cz + ty, r20 * cx + r21 * cy + r22 * cz + tz
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / n, dy / n, dz / n
    s = math.hypot(dx, dy)  # sin of the angle between that direction and the optical axis
    if s < 1e-12:
        return None
    kx, ky, c = dy / s, -dx / s, dz  # unit axis k = d x z / s = (dy, -dx, 0) / s
    v = 1.0 - c
    A = ((1.0 + v * (kx * kx - 1.0), v * kx * ky, s * ky),
         (v * kx * ky, 1.0 + v * (ky * ky - 1.0), -s * kx),
         (-s * ky, s * kx, c))
    return A, Rm


def px_per_mm(K: np.ndarray, R: np.ndarray, t: np.ndarray, point=HEAD_CENTER) -> float:
    """px per mm at model `point` (mm) in the view of camera K [R | t]: its focal length over the
    point's depth."""
    depth = float(np.asarray(R, np.float64)[2] @ np.asarray(point, np.float64) + np.ravel(t)[2])
    return float(np.asarray(K)[0, 0]) / max(depth, 1e-9)


def viewing_angles(R: np.ndarray, t: np.ndarray, center=HEAD_CENTER) -> tuple[float, float, float]:
    """(yaw, pitch, roll) degrees of the head as a camera (X_cam = R X + t) sees it: the pose
    angles of R turned so that the optical axis points from the camera centre at the model point
    `center` (mm). A baked view looks straight at `center`, so its viewing angles are its pose;
    a photo's face off the image centre is seen atan(x/z) further round than R's yaw says (5-8
    degrees on UMIST's crops, which put the nose near the border; < 0.3 on 90 % of LFW)."""
    turn = _viewing_turn(R, t, center)
    if turn is None:
        return pose_angles(R)
    A, Rm = turn
    return pose_angles([[sum(A[i][k] * Rm[k][j] for k in range(3)) for j in range(3)] for i in range(3)])


def viewing_yaw(R: np.ndarray, t: np.ndarray, center=HEAD_CENTER) -> float:
    """The yaw of `viewing_angles` alone (degrees; its third row of the turned rotation only)."""
    turn = _viewing_turn(R, t, center)
    if turn is None:
        return pose_angles(R)[0]
    (_, _, a2), Rm = turn
    m20, m22 = (sum(a2[k] * Rm[k][j] for k in range(3)) for j in (0, 2))
    return math.degrees(math.atan2(m20, -m22))


def estimate_camera(landmarks2d: np.ndarray, table_or_landmarks3d, K: np.ndarray,
                    visible: np.ndarray | None = None, max_error: float | None = None,
                    guess: Camera | None = None, refine: bool = True, kernel: str = "auto",
                    scale: float | None = None) -> Camera:
    """Fit R, t of the input camera with fixed intrinsics (paper Sec. III-B).

    Args:
        landmarks2d: float (68, 2) detected landmarks (pixels).
        table_or_landmarks3d: a `LookupTable` (its ``landmarks3d`` and ``landmarks_visible`` are
            used) or float (68, 3) 3D landmarks (mm; NaN rows for points with no fixed vertex).
        K: float (3, 3) intrinsics K^I.
        visible: bool (68,) overrides the table's visibility (e.g. that of the view nearest the
            input pose).
        max_error: when given, raise ItemError ``bad_pose_fit`` if the normalized reprojection
            error exceeds it (or the fit is degenerate).
        guess: start LM refinement from this camera instead of solving from scratch.
        refine: run the LM refinement (minimizing the reprojection error); False gives the
            global SQPnP solution alone (enough to tell the face's side and to start the LM fit
            of each shape from).
        kernel: the LM refinement's (`refine_pose`).
        scale: `landmark_scale(landmarks2d)` when already at hand (one image fits several
            shapes to the same landmarks).
    Returns:
        Camera with pose angles, error = mean reprojection error / `landmark_scale`.
    """
    if hasattr(table_or_landmarks3d, "landmarks3d"):
        L3 = np.asarray(table_or_landmarks3d.landmarks3d, np.float64)
        if visible is None:
            visible = table_or_landmarks3d.landmarks_visible
    else:
        L3 = np.asarray(table_or_landmarks3d, np.float64)
    L2 = np.asarray(landmarks2d, np.float64)
    if L2.shape != (ibug.N_LANDMARKS, 2) or L3.shape != (ibug.N_LANDMARKS, 3):
        raise ValueError(f"expected (68, 2) and (68, 3) landmarks, got {L2.shape} and {L3.shape}")
    K = np.asarray(K, np.float64)
    ok = fit_mask(L2, L3, visible)
    n = int(ok.sum())
    if n < 6:
        raise ItemError("bad_pose_fit", f"only {n} usable landmarks for PnP (need 6)")
    obj = np.ascontiguousarray(L3[ok]).reshape(-1, 1, 3)
    img = np.ascontiguousarray(L2[ok]).reshape(-1, 1, 2)
    if guess is not None:
        R, t = np.asarray(guess.R, np.float64), np.asarray(guess.t, np.float64).reshape(3)
    else:
        # SQPnP: a global, non-iterative solver (no initial guess, no planar/degenerate traps)
        try:
            found, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:  # SQPnP refuses near-degenerate normalized points (very long focal)
            found, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP)
        if not found:
            raise ItemError("bad_pose_fit", "solvePnP found no pose")
        R, t = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        err_px = None
    if refine or guess is not None:
        R, t, err_px = refine_pose(obj, img, K, R, t, kernel)
    if err_px is None:  # the SQPnP pose as it is: its error alone
        err_px = refine_pose(obj, img, K, R, t, kernel, iterations=0)[2]
    cam = Camera(K=K, R=R, t=t, n_points=n)
    cam.error = err_px / (landmark_scale(L2) if scale is None else scale)
    cam.yaw, cam.pitch, cam.roll = pose_angles(R)
    if max_error is not None:
        check_camera(cam, L3[ok], max_error)
    return cam


def check_camera(cam: Camera, points3d: np.ndarray, max_error: float) -> None:
    """Raise ItemError ``bad_pose_fit`` when `cam` puts any of `points3d` (N, 3) behind it or
    its normalized reprojection error exceeds `max_error`."""
    depth = np.asarray(points3d, np.float64).reshape(-1, 3) @ cam.R[2] + cam.t[2]  # camera z of each
    if not depth.min() > 0:
        raise ItemError("bad_pose_fit", "PnP put the face behind the camera")
    if not np.isfinite(cam.error) or cam.error > max_error:
        raise ItemError("bad_pose_fit", f"landmark reprojection error {cam.error:.3f} x inter-ocular "
                        f"distance exceeds render.max_pose_error = {max_error}")


def retilted(cam: Camera, pitch_change: float, points3d: np.ndarray, points2d: np.ndarray) -> Camera:
    """`cam` with `pitch_change` degrees more pitch (yaw and roll kept) and its translation
    refitted to the landmarks by linear least squares, so the face stays where the photo shows it:
    with (w, v) a point's normalized image coordinates, t0 - w t2 = w (RX)2 - (RX)0 and
    t1 - v t2 = v (RX)2 - (RX)1, solved through their 3 x 3 normal equations.

    Args: points3d float (N, 3) model points (mm); points2d float (N, 2) their pixels (N >= 2).
    Returns: a Camera with pose angles set and the fit's error and n_points kept."""
    R = rotation_from_angles(cam.yaw, cam.pitch + pitch_change, cam.roll)
    K = cam.K
    x = np.asarray(points2d, np.float64).reshape(-1, 2)
    w = (x[:, 0] - K[0, 2] - K[0, 1] * (x[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    v = (x[:, 1] - K[1, 2]) / K[1, 1]
    RX = np.asarray(points3d, np.float64).reshape(-1, 3) @ R.T
    b0, b1 = w * RX[:, 2] - RX[:, 0], v * RX[:, 2] - RX[:, 1]
    n, sw, sv = float(len(x)), w.sum(), v.sum()
    M = np.array([[n, 0.0, -sw], [0.0, n, -sv], [-sw, -sv, float((w * w + v * v).sum())]])
    t = np.linalg.solve(M, [b0.sum(), b1.sum(), -float((w * b0 + v * b1).sum())])
    out = Camera(K=K, R=R, t=t, error=cam.error, n_points=cam.n_points)
    out.yaw, out.pitch, out.roll = pose_angles(R)
    return out


def mirrored(cam: Camera) -> Camera:
    """The camera that sees the mirrored photo of a (nearly) symmetric head as `cam` sees the
    photo: R' = Fx R Fx, t' = Fx t (Fx = diag(-1, 1, 1)); its pose angles set, error and points
    not (a start for a fit, not a fit)."""
    fx = np.diag([-1.0, 1.0, 1.0])
    out = Camera(K=cam.K, R=fx @ cam.R @ fx, t=fx @ cam.t)
    out.yaw, out.pitch, out.roll = pose_angles(out.R)
    return out


class PoseFitter:
    """Input cameras for each generic shape of a set of baked views.

    Args:
        views: shape index -> its views, frontal-most first: objects with ``landmarks3d``,
            ``landmarks_visible``, ``yaw`` and ``pitch`` (the render's prepared tables).
        refit_visible: refit on the landmarks seen by the view nearest the first estimate (drops
            the far-side points of turned faces); else always those of the frontal-most view.
        max_error: `check_camera` bound of `fit` (``render.max_pose_error``).
        kernel: the LM refinement's (`refine_pose`).
    """

    def __init__(self, views: dict, refit_visible: bool = True, max_error: float = DEFAULT_MAX_ERROR,
                 kernel: str = "auto"):
        self.views = views
        self.refit_visible = refit_visible
        self.max_error = max_error
        self.kernel = kernel
        # per shape: float (M, 3) its landmarks with a fixed 3D point (all but the jaw)
        self.fixed_landmarks = {s: v[0].landmarks3d[np.isfinite(v[0].landmarks3d).all(1)] for s, v in views.items()}

    def frontal(self, landmarks: np.ndarray, shape: int, K: np.ndarray, refine: bool = True,
                scale: float | None = None, shown: np.ndarray | None = None) -> Camera:
        """PnP from scratch on the landmarks the shape's frontal-most view sees (and the photo
        shows, `shown`; see `fit_visible`; no checks); `refine=False`: the SQPnP solution
        without LM refinement."""
        t = self.views[shape][0]
        return estimate_camera(landmarks, t.landmarks3d, K, visible=fit_visible(t.landmarks_visible, shown),
                               refine=refine, kernel=self.kernel, scale=scale)

    def fit(self, landmarks: np.ndarray, shape: int, K: np.ndarray, guess: Camera | None = None,
            scale: float | None = None, shown: np.ndarray | None = None) -> Camera:
        """Input camera for `shape`.

        From scratch: PnP on the landmarks its frontal-most view sees, then (refit_visible) LM
        again on those seen by its view nearest the estimated pose. From a `guess` (the fit of
        another shape to the same landmarks): one LM refinement on the landmarks seen by the
        view nearest the guessed pose. `scale`: `landmark_scale(landmarks)` when at hand.
        `shown`: bool (68,) the points the photo shows (the landmarks stage's visibility; None:
        all), intersected with each view's (`fit_visible`).
        Raises ItemError ``bad_pose_fit`` (`max_error`).
        """
        tabs = self.views[shape]

        def nearest(c):
            if not self.refit_visible:
                return tabs[0]
            return min(tabs, key=lambda t: abs(t.yaw - c.yaw) + abs(t.pitch - c.pitch))

        if guess is not None:
            near = nearest(guess)
            cam = estimate_camera(landmarks, near.landmarks3d, K, visible=fit_visible(near.landmarks_visible, shown),
                                  guess=guess, kernel=self.kernel, scale=scale)
        else:
            cam = self.frontal(landmarks, shape, K, scale=scale, shown=shown)
            near = nearest(cam)
            if not np.array_equal(near.landmarks_visible, tabs[0].landmarks_visible):
                cam = estimate_camera(landmarks, near.landmarks3d, K, visible=fit_visible(near.landmarks_visible, shown),
                                      kernel=self.kernel, guess=cam, scale=scale)
        check_camera(cam, self.fixed_landmarks[shape], self.max_error)
        return cam

    def fit_points(self, landmarks: np.ndarray, shape: int, shown: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(float (N, 3) mm, float (N, 2) px): the landmarks of `shape` with a fixed 3D point that
        its frontal-most view sees and the photo shows (`shown`), paired with their pixels."""
        t = self.views[shape][0]
        L3 = np.asarray(t.landmarks3d, np.float64)
        ok = fit_mask(landmarks, L3, fit_visible(t.landmarks_visible, shown))
        return L3[ok], np.asarray(landmarks, np.float64)[ok]


MIN_FIT_POINTS = 6  # fewer shown points than this: the view's visibility alone


def fit_visible(view_visible: np.ndarray, shown: np.ndarray | None) -> np.ndarray:
    """The points a PnP may use: seen in the baked view and, when known, shown by the photo
    (`shown`, the landmarks stage's per-point visibility: the far side of a turned face is not
    fitted). With fewer than `MIN_FIT_POINTS` in both, the view's alone."""
    vis = np.asarray(view_visible, bool)
    if shown is None:
        return vis
    both = vis & np.asarray(shown, bool)
    return both if both.sum() >= MIN_FIT_POINTS else vis
