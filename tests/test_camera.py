"""Input camera: pose angles, PnP with fixed intrinsics, bad fits, and the iBUG flip."""

from __future__ import annotations

import numpy as np
import pytest

from facesynth import ibug
from facesynth.render import camera
from facesynth.render.native import available
from facesynth.errors import ItemError


def synthetic_landmarks3d() -> np.ndarray:
    """The synthetic face's 68 landmarks (mm), NaN for the jaw contour like the SFM."""
    from synthetic import synthetic_scene

    return synthetic_scene(context="face").landmarks3d.astype(np.float64)


@pytest.fixture(scope="module")
def L3() -> np.ndarray:
    return synthetic_landmarks3d()


def project(L3, yaw, pitch, roll, K, distance=900.0):
    R = camera.rotation_from_angles(yaw, pitch, roll)
    t = np.array([3.0, -5.0, distance]) - R @ np.array([0.0, 6.0, -22.0])
    cam = camera.Camera(K=K, R=R, t=t)
    return cam.project(np.nan_to_num(L3)), R, t


@pytest.mark.parametrize("angles", [(0, 0, 0), (35, -10, 5), (-60, 20, -15), (80, 5, 170)])
def test_pose_angles_round_trip(angles):
    R = camera.rotation_from_angles(*angles)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(camera.pose_angles(R), angles, atol=1e-9)


def test_angles_match_the_baked_target_cameras():
    from facesynth import bake

    for pose in [(22, 0, 0), (40, 10, 0), (-55, 0, 8)]:
        _, R, _ = bake.target_camera(*pose)
        assert np.allclose(camera.pose_angles(R), pose, atol=1e-9)


def test_positive_yaw_shows_the_right_cheek(L3):
    """yaw > 0: the nose points to the image's right and the right eye (36) is nearer."""
    K = camera.intrinsics(400, 400)
    q, R, t = project(L3, 40, 0, 0, K)
    depth = L3 @ R.T + t
    assert q[ibug.NOSE_TIP, 0] > 0.5 * (q[36, 0] + q[45, 0])
    assert depth[36, 2] < depth[45, 2]


@pytest.mark.parametrize("pose", [(0, 0, 0), (25, 5, -3), (-45, -10, 8), (70, 0, 0)])
def test_estimate_camera_recovers_a_known_pose(L3, pose):
    K = camera.intrinsics(320, 320, focal=3.0)
    q, R, t = project(L3, *pose, K)
    rng = np.random.default_rng(0)
    noisy = q + rng.normal(0, 0.3, q.shape)
    cam = camera.estimate_camera(noisy, L3, K, max_error=0.05)
    assert abs(cam.yaw - pose[0]) < 2.0 and abs(cam.pitch - pose[1]) < 2.0 and abs(cam.roll - pose[2]) < 2.0
    assert cam.error < 0.02
    assert cam.n_points == int(np.isfinite(L3).all(1).sum())
    assert np.allclose(cam.center, -R.T @ t, atol=60)  # depth is the least constrained


@pytest.mark.skipif(not available("pose"), reason="facesynth's C kernels are not built (no compiler at install)")
@pytest.mark.parametrize("pose", [(0, 0, 0), (30, -8, 4), (-65, 12, -10)])
def test_native_pose_refinement_reaches_the_opencv_optimum(L3, pose):
    """The C refinement minimizes the same reprojection error as cv2.solvePnPRefineLM: from the
    same rough start both land on the same cost and (to a tiny fraction of a pixel) the same
    projection of the face."""
    K = camera.intrinsics(320, 320, focal=3.0)
    q, R, t = project(L3, *pose, K)
    ok = np.isfinite(L3).all(1)
    noisy = q[ok] + np.random.default_rng(1).normal(0, 0.5, (ok.sum(), 2))
    R0 = camera.rotation_from_angles(pose[0] + 6, pose[1] - 4, pose[2] + 3)
    t0 = t + np.array([4.0, -3.0, 40.0])
    fits = {c: camera.refine_pose(L3[ok], noisy, K, R0, t0, kernel="auto" if c else "opencv") for c in (True, False)}

    def cost(Rt):
        c = camera.Camera(K=K, R=Rt[0], t=Rt[1])
        return float(((c.project(L3[ok]) - noisy) ** 2).sum())

    assert cost(fits[True]) <= cost(fits[False]) * (1 + 1e-6)
    pa = camera.Camera(K=K, R=fits[True][0], t=fits[True][1]).project(L3[ok])
    pb = camera.Camera(K=K, R=fits[False][0], t=fits[False][1]).project(L3[ok])
    assert np.abs(pa - pb).max() < 0.01
    assert np.allclose(fits[True][0] @ fits[True][0].T, np.eye(3), atol=1e-9)  # still a rotation
    for native in (True, False):  # the mean reprojection error each returns is that of its pose
        assert abs(fits[native][2] - np.linalg.norm((pa if native else pb) - noisy, axis=1).mean()) < 1e-6


@pytest.mark.skipif(not available("pose"), reason="facesynth's C kernels are not built (no compiler at install)")
def test_unrefined_error_and_given_scale_are_the_same_numbers(L3):
    """The SQPnP pose's error (no LM) computed in C equals OpenCV's projectPoints; passing
    the landmark scale (what the renderer does once per image) gives the same camera."""
    K = camera.intrinsics(320, 320)
    q, _, _ = project(L3, 25, -5, 3, K)
    q = q + np.random.default_rng(2).normal(0, 0.8, q.shape)
    a = camera.estimate_camera(q, L3, K, refine=False, kernel="auto")
    b = camera.estimate_camera(q, L3, K, refine=False, kernel="opencv")
    assert np.allclose(a.R, b.R) and a.error > 0 and abs(a.error - b.error) < 1e-9 * b.error
    c = camera.estimate_camera(q, L3, K, scale=camera.landmark_scale(q))
    d = camera.estimate_camera(q, L3, K)
    assert c.error == d.error and np.array_equal(c.R, d.R)


def test_uses_only_fixed_and_visible_landmarks(L3):
    K = camera.intrinsics(320, 320)
    q, _, _ = project(L3, 20, 0, 0, K)
    contour = [i for i in ibug.JAW if i != ibug.CHIN]
    q[contour] += 40.0  # contour points have no fixed 3D vertex: never used, whatever their value
    vis = np.isfinite(L3).all(1)
    vis[ibug.LEFT_EYE] = False
    q[ibug.LEFT_EYE] += 50  # hidden points may be wildly off
    cam = camera.estimate_camera(q, L3, K, visible=vis, max_error=0.02)
    assert abs(cam.yaw - 20) < 0.5
    assert cam.n_points == int(vis.sum())


def test_bad_fit_is_an_item_error(L3):
    K = camera.intrinsics(320, 320)
    q, _, _ = project(L3, 10, 0, 0, K)
    scrambled = q[np.random.default_rng(1).permutation(68)]
    with pytest.raises(ItemError) as e:
        camera.estimate_camera(scrambled, L3, K, max_error=0.12)
    assert e.value.code == "bad_pose_fit"
    few = np.full((68, 3), np.nan)
    few[30:33] = L3[30:33]
    with pytest.raises(ItemError) as e:
        camera.estimate_camera(q, few, K)
    assert e.value.code == "bad_pose_fit"


def test_error_is_normalized_by_interocular_distance(L3):
    K = camera.intrinsics(320, 320)
    q, _, _ = project(L3, 0, 0, 0, K)
    shifted = q.copy()
    shifted[ibug.NOSE] += [0.0, 3.0]
    c1 = camera.estimate_camera(shifted, L3, K)
    c2 = camera.estimate_camera(shifted * 2.0, L3, camera.intrinsics(640, 640))  # same face, twice the pixels
    assert c1.error > 0.005
    assert np.isclose(c1.error, c2.error, rtol=0.05)


def test_flip_permutation_is_a_mirror_involution(L3):
    perm = ibug.FLIP_PERMUTATION
    assert sorted(perm) == list(range(68)) and np.array_equal(perm[perm], np.arange(68))
    assert perm[36] == 45 and perm[39] == 42 and perm[48] == 54 and perm[0] == 16
    assert all(perm[i] == i for i in (8, 27, 28, 29, 30, 33, 51, 57, 62, 66))
    K = camera.intrinsics(300, 300)
    q, _, _ = project(L3, 30, 0, 0, K)
    f = ibug.flip_landmarks(q, 300)
    assert np.allclose(ibug.flip_landmarks(f, 300), q, atol=1e-4)
    # index 36 (the right eye's outer corner) is on the image's left in any upright face,
    # mirrored or not: it is the mirror of the old 45
    assert q[36, 0] < q[45, 0] and f[36, 0] < f[45, 0]
    assert np.isclose(f[36, 0], 299 - q[45, 0], atol=1e-4)
    # the mirrored face of a symmetric model is the model seen from the mirrored pose
    cam = camera.estimate_camera(f, L3, K)
    assert abs(cam.yaw + 30) < 2.0


def test_reference_layout_is_symmetric_and_inside():
    ref = ibug.REFERENCE_LAYOUT
    m = ref.copy()
    m[:, 0] = 1 - m[:, 0]
    assert np.allclose(m[ibug.FLIP_PERMUTATION], ref, atol=1e-6)
    assert (ref > 0.2).all() and (ref < 0.8).all()
    assert ref[ibug.RIGHT_EYE_OUTER, 0] < 0.5 < ref[ibug.LEFT_EYE_OUTER, 0]


@pytest.mark.parametrize("yaw, pitch, pan", [(75.0, 0.0, 7.0), (37.0, 10.0, -6.0), (-55.0, -5.0, 6.0), (0.0, 0.0, 8.0)])
def test_viewing_angles_of_an_off_centre_face_are_the_pose_it_is_seen_at(yaw, pitch, pan):
    """A camera looking at the head from (yaw, pitch), then turned in place so the face sits off
    the image centre (a crop that is not centred on the face), still sees the face at (yaw,
    pitch): its viewing angles say so, while R's yaw moves by about the pan."""
    R0 = camera.rotation_from_angles(yaw, pitch, 0.0)
    t0 = np.array([0.0, 0.0, 900.0]) - R0 @ np.array(camera.HEAD_CENTER)
    assert np.allclose(camera.viewing_angles(R0, t0), camera.pose_angles(R0), atol=1e-9)  # centred: the same
    from synthetic import pan_rotation

    Q = pan_rotation(pan)
    R, t = Q @ R0, Q @ t0
    cam = camera.Camera(K=np.eye(3), R=R, t=t)
    vy, vp, vr = cam.viewing_angles()
    assert abs(vy - yaw) < 1e-6 and abs(vp - pitch) < 1e-6 and abs(vr) < 1e-6
    assert abs(cam.viewing_yaw() - vy) < 1e-9  # the yaw alone, as the render reads it
    assert abs(abs(camera.pose_angles(R)[0] - yaw) - abs(pan)) < 1.5


def test_head_center_is_the_point_the_baked_views_orbit():
    from facesynth.bake import DEFAULT_CENTER

    assert tuple(camera.HEAD_CENTER) == tuple(DEFAULT_CENTER)


def test_retilted_camera_changes_the_pitch_alone_and_keeps_the_face_in_place():
    """The render's warp camera for render.tilt_levelled < 1: pitch moved, yaw and roll kept, the
    translation refitted so the landmarks stay where the photo has them (in the least squares)."""
    rng = np.random.default_rng(3)
    X = rng.normal(0.0, 40.0, (50, 3))
    K = camera.intrinsics(250, 250)
    cam = camera.Camera(K=K, R=camera.rotation_from_angles(12.0, -15.0, 4.0), t=np.array([6.0, -9.0, 950.0]))
    cam.yaw, cam.pitch, cam.roll = camera.pose_angles(cam.R)
    x = cam.project(X)
    same = camera.retilted(cam, 0.0, X, x)
    assert np.allclose(same.t, cam.t) and np.allclose(same.R, cam.R)
    half = camera.retilted(cam, 7.5, X, x)
    assert np.allclose((half.yaw, half.pitch, half.roll), (12.0, -7.5, 4.0))
    centre = x.mean(0)
    assert np.linalg.norm(half.project(X).mean(0) - centre) < 1.0  # the face where the photo shows it
    assert abs(np.linalg.norm(half.t) - np.linalg.norm(cam.t)) < 0.02 * np.linalg.norm(cam.t)  # same size
