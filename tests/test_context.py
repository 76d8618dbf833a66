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
from synthetic import synthetic_scene
from facesynth.tables import REGION_BACK_PLANE, REGION_SIDE_PLANE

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
    r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False))
    out = r.render(photo, landmarks, "synthetic")
    view, table = out.views[0].image, tables[1]
    if pose[0]:
        assert out.flipped == (pose[0] < 0)  # a photo showing the other side is mirrored first
    background = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    assert background.mean() > 0.4
    # beyond the head's outline (2 px of anti-aliasing by the cubic sampling), no background
    # pixel has the head's colour
    outline = cv2.dilate((~background).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    far = background & ~outline
    assert not (view[far][:, 2] > 120).any(), f"{(view[far][:, 2] > 120).sum()} background pixels took the head's red"
    # where the photo sees the plane, the view shows its texture at the table's 3D point
    cam = out.views[0].camera
    U = table.U.astype(np.float64)
    if out.flipped:  # the mirrored photo of the (symmetric) scene: the texture is mirrored too
        U = U * np.array([-1.0, 1.0, 1.0])
    q = (table.U.reshape(-1, 3).astype(np.float64) @ cam.R.T + cam.t) @ cam.K.T
    xy = (q[:, :2] / q[:, 2:3]).reshape(224, 224, 2)
    in_photo = (xy > 3).all(2) & (xy < 246).all(2)
    plane = far & in_photo & (table.region == REGION_BACK_PLANE)
    assert plane.sum() > 5000
    err = np.abs(view[plane].astype(np.float64) - plane_texture(U[plane])).max(1)
    assert np.median(err) < 4 and np.percentile(err, 95) < 12


def test_the_head_keeps_its_colour_in_the_view(scene_tables):
    """The other direction: the head and face of the view come from the head in the photo."""
    scene, tables = scene_tables
    photo, landmarks = synthetic_photo(scene, (0, 0, 0))
    r = render.Renderer(tables, render.RenderSettings(targets=[40], aligned=False, symmetry=False))
    view = r.render(photo, landmarks, "synthetic").views[0].image
    body = ~np.isin(tables[1].region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    inner = cv2.erode(body.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.median(view[inner][:, 2]) > 200
