"""Ray casting into lookup tables: camera conventions, reprojection identity, depth ordering,
landmark visibility, eye masks, the bake command (skip / rebake / user mesh) and the full
default bake of the Surrey Face Model."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from facesynth import bake, config
from facesynth.errors import ConfigError
from synthetic import synthetic_face, synthetic_scene
from facesynth.tables import (REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_NONE, REGION_SIDE_PLANE,
                              LookupTable, load_index)

DEFAULT_YAWS = [0, 22, 40, 55, 75]
# 0-based iBUG points on the subject's left, hidden at yaw 75 by nose, brow and cheek: outer brow,
# eye outer corner and lower lid, nostril, mouth corner (the upper lid may peek over a flat nose)
FAR_SIDE = [24, 25, 26, 34, 35, 45, 46, 47, 53, 54, 55]
FAR_EYE = [42, 43, 44, 45, 46, 47]
NEAR_EYE = [36, 37, 38, 39, 40, 41]


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene()


def project(table: LookupTable, P: np.ndarray) -> np.ndarray:
    q = (np.asarray(P, np.float64) @ table.R.T + table.t) @ table.K.T
    return q[:, :2] / q[:, 2:3]


def assert_reprojection(table: LookupTable, min_coverage: float = 0.3, borrowed: np.ndarray | None = None) -> None:
    """Every pixel's 3D point lies on its own ray (but the `borrowed` ones, bool (H, W))."""
    valid = np.isfinite(table.U).all(-1)
    assert valid.sum() > min_coverage * valid.size
    on_ray = valid & (~borrowed if borrowed is not None else True)
    ii, jj = np.nonzero(on_ray)
    xy = project(table, table.U[on_ray])
    err = np.hypot(xy[:, 0] - jj, xy[:, 1] - ii)
    assert err.max() < 0.5, f"{table.name}: max reprojection error {err.max():.3f} px"
    assert (table.region[valid] != REGION_NONE).all() and (table.region[~valid] == REGION_NONE).all()
    n = table.normal[valid]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-3)
    assert np.isnan(table.normal[~valid]).all()


def side_of_head(t: LookupTable) -> np.ndarray:
    """bool (H, W): head pixels left of the face in rows with face (what `bake.head_side` may
    borrow on a view with yaw > 0)."""
    face = t.region == REGION_FACE
    first = np.where(face.any(1), face.argmax(1), -1)
    cols = np.arange(t.region.shape[1])[None, :]
    return (t.region == REGION_HEAD) & (cols < first[:, None])


def assert_nose_tip_seen(table: LookupTable) -> None:
    """Of the 2x2 pixels around the nose tip's projection, the one whose ray passes closest to
    the tip hits the face right at the tip (at profile the tip is on the silhouette, so the
    nearest pixel centre may just miss it)."""
    tip = table.landmarks3d[30].astype(np.float64)
    x, y = project(table, tip[None])[0]
    cand = [(int(np.floor(y)) + dy, int(np.floor(x)) + dx) for dy in (0, 1) for dx in (0, 1)]
    dist = [np.linalg.norm(table.U[i, j] - tip) if np.isfinite(table.U[i, j]).all() else np.inf for i, j in cand]
    i, j = cand[int(np.argmin(dist))]
    assert table.region[i, j] == REGION_FACE and min(dist) < 3.0, f"{table.name}: nose tip not seen"


def silhouette(scene: bake.Scene, table: LookupTable, view: bake.ViewSpec) -> np.ndarray:
    """bool (H, W): pixels whose ray hits the head or face in front of the back plane (the
    planes removed; the back plane passes through the head and hides what is behind it)."""
    keep = scene.tri_region <= REGION_HEAD
    if scene.background is not None:
        keep &= (scene.mesh.triangles[:, :, 2] >= scene.background.z + 0.5).all(1)
    body = bake.Scene(mesh=trimesh.Trimesh(scene.mesh.vertices, scene.mesh.faces[keep], process=False),
                      tri_region=scene.tri_region[keep], landmarks3d=scene.landmarks3d,
                      eye_centers=scene.eye_centers, eye_radii=scene.eye_radii)
    t = bake.bake_view(body, table.yaw, table.pitch, table.roll, view)
    return t.region != REGION_NONE


def assert_depth_order(scene: bake.Scene, table: LookupTable, view: bake.ViewSpec = bake.ViewSpec()) -> None:
    # the ray through the nose tip's pixel hits the face, at the nose tip, not the background
    assert_nose_tip_seen(table)
    # background planes appear only outside the head's silhouette, and never in front of it
    sil = silhouette(scene, table, view)
    planes = np.isin(table.region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
    # Embree is not watertight: a ray through a shared edge may slip between two triangles
    # (one pixel in a few views); a plane in front of the head would show as a blob
    assert (planes & sil).sum() <= 2
    assert (~np.isin(table.region[sil], (REGION_FACE, REGION_HEAD))).sum() <= 2


def assert_visibility(table: LookupTable) -> None:
    finite = np.isfinite(table.landmarks3d).all(1)
    assert not table.landmarks_visible[~finite].any()  # no fixed point: never "visible"
    if table.yaw == 0 and table.pitch == 0:
        assert table.landmarks_visible[17:][finite[17:]].all()
    if table.yaw == 75:
        assert not table.landmarks_visible[FAR_SIDE].any()
        assert table.landmarks_visible[FAR_EYE].sum() <= 2
        assert table.landmarks_visible[NEAR_EYE].all()
        assert table.landmarks_visible[30]  # nose tip


def test_target_camera_conventions():
    view = bake.ViewSpec()
    for pose in [(0, 0, 0), (40, 0, 0), (75, -20, 10), (-30, 15, -5)]:
        K, R, t = bake.target_camera(*pose, view)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        c = R @ np.array(view.center) + t
        assert np.allclose(c, [0, 0, view.distance])  # orbit centre at the fixed distance ...
        assert np.allclose((K @ c)[:2] / c[2], [111.5, 111.5])  # ... on the principal point
    # yaw > 0: the nose turns towards the image's right; the subject's right eye is image-left
    K, R, t = bake.target_camera(40, 0, 0, view)
    nose = (K @ (R @ np.array([0.0, 0.0, 30.0]) + t))
    assert nose[0] / nose[2] > 111.5 + 10
    K, R, t = bake.target_camera(0, 0, 0, view)
    right_eye = K @ (R @ np.array([-30.0, 35.0, -30.0]) + t)
    assert right_eye[0] / right_eye[2] < 111.5 and right_eye[1] / right_eye[2] < 111.5
    # pitch > 0: the nose points down in the image; roll > 0: counter-clockwise in the image
    K, R, t = bake.target_camera(0, 20, 0, view)
    nose = K @ (R @ np.array([0.0, 6.0, 30.0]) + t)
    assert nose[1] / nose[2] > 111.5 + 5
    K, R, t = bake.target_camera(0, 0, 30, view)
    top = K @ (R @ np.array([0.0, 106.0, -22.0]) + t)
    assert top[0] / top[2] < 111.5 - 10
    assert np.allclose(bake.ViewSpec(principal_point=(100.0, 90.0)).K[:2, 2], [100, 90])


def test_angles_match_pose_estimation():
    camera = pytest.importorskip("facesynth.render.camera")
    for pose in [(0, 0, 0), (22, 0, 0), (75, 10, -5), (-40, -15, 20)]:
        R = bake.pose_rotation(*pose)
        assert np.allclose(R, camera.rotation_from_angles(*pose))
        assert np.allclose(camera.pose_angles(R), pose, atol=1e-9)


def test_synthetic_scene_is_fast_and_complete():
    t0 = time.perf_counter()
    s = synthetic_scene()
    assert time.perf_counter() - t0 < 2.0  # < 1 s alone; slack for a loaded CI machine
    regions = set(np.unique(s.tri_region))
    assert regions == {REGION_FACE, REGION_HEAD, REGION_BACK_PLANE}  # the frontal background
    assert set(np.unique(s.for_yaw(75).tri_region)) == regions | {REGION_SIDE_PLANE}
    assert s.landmarks3d.shape == (68, 3) and s.landmarks3d.dtype == np.float32
    assert np.isnan(s.landmarks3d[:8]).all() and np.isfinite(s.landmarks3d[17:60]).all()


@pytest.mark.parametrize("yaw", DEFAULT_YAWS)
def test_synthetic_views(scene, yaw):
    view = bake.ViewSpec()
    table = bake.bake_view(scene, yaw, 0, 0, view)
    assert table.U.shape == (224, 224, 3) and table.U.dtype == np.float32
    assert table.name == f"shape00_yaw{yaw:02d}_pitch00"
    assert_reprojection(table)
    assert_depth_order(scene, table, view)
    assert_visibility(table)


def test_pitch_roll_and_custom_view(scene):
    view = bake.ViewSpec(size=(120, 160), focal=500.0, principal_point=(70.0, 64.0), distance=900.0)
    for pose in [(30, 20, 0), (30, -25, 10), (0, 0, -15)]:
        table = bake.bake_view(scene, *pose, view)
        assert table.U.shape == (120, 160, 3)
        assert_reprojection(table)
        assert_depth_order(scene, table, view)


def test_negative_yaw_moves_the_side_plane(scene):
    right = bake.bake_view(scene, 75, 0, 0)
    left = bake.bake_view(scene, -75, 0, 0)
    xs_r = np.nonzero(right.region == REGION_SIDE_PLANE)[1]
    xs_l = np.nonzero(left.region == REGION_SIDE_PLANE)[1]
    assert xs_r.mean() > 140 and xs_l.mean() < 84  # always in front of the face, on the far side
    assert np.array_equal(left.region, right.region[:, ::-1]) or \
        (left.region != right.region[:, ::-1]).mean() < 0.01  # the scene is nearly symmetric
    assert_depth_order(scene.for_yaw(-75), left)
    # far side of a negative yaw is the subject's right
    assert not left.landmarks_visible[NEAR_EYE].any() and left.landmarks_visible[[42, 43, 44, 45]].all()


def test_eye_mask(scene):
    t0 = bake.bake_view(scene, 0, 0, 0)
    assert (t0.region[t0.eye_mask] == REGION_FACE).all()
    for eye in (bake.RIGHT_EYE, bake.LEFT_EYE):
        cx, cy = np.rint(project(t0, scene.landmarks3d[eye].mean(0)[None])[0]).astype(int)
        assert t0.eye_mask[cy, cx]
    lab = np.nonzero(t0.eye_mask)[1]
    assert (lab < 111.5).any() and (lab > 111.5).any()
    assert 100 < t0.eye_mask.sum() < 3000  # the eyes, not the whole face
    t75 = bake.bake_view(scene, 75, 0, 0)
    assert t75.eye_mask.sum() < t0.eye_mask.sum()


def test_face_context_has_empty_background():
    s = synthetic_scene(context="face")
    t = bake.bake_view(s, 40, 0, 0)
    assert set(np.unique(t.region)) == {REGION_NONE, REGION_FACE}
    assert_reprojection(t, min_coverage=0.1)


def test_table_roundtrip_and_meta(scene, tmp_path):
    t = bake.bake_view(scene, 22, 0, 0)
    p = t.save(tmp_path / f"{t.name}.npz")
    with np.load(p, allow_pickle=False) as z:
        assert {"U", "region", "normal", "eye_mask", "landmarks3d", "landmarks_visible", "K", "R", "t",
                "yaw", "pitch", "roll", "shape_index", "meta"} <= set(z.files)
    back = LookupTable.load(p)
    assert np.array_equal(back.U, t.U, equal_nan=True) and back.meta["facesynth_version"]
    assert back.meta["model_sha256"] == "synthetic-ellipsoid-v1"


def test_config_validation():
    ok = config.load_config(bake.SCHEMA, None, ["bake.poses=[[0,0,0],[30,10,0],45]"], {"io": {"out": "x"}})
    assert bake.parse_poses(ok["bake"]["poses"]) == [(0, 0, 0), (30, 10, 0), (45, 0, 0)]
    for bad in ["bake.poses=[[0,0],[0]]", "bake.poses=[[120,0,0]]", "bake.poses=[]", "bake.size=[224]",
                "bake.context=room", "bake.center=[1,2]", "bake.poses=[{yaw: 10, tilt: 3}]"]:
        with pytest.raises(ConfigError):
            config.load_config(bake.SCHEMA, None, [bad], {"io": {"out": "x"}})
    with pytest.raises(ConfigError, match="io.out"):
        config.load_config(bake.SCHEMA, None, [], {})


def _user_mesh(tmp_path: Path) -> tuple[Path, Path]:
    face = synthetic_face()
    mesh = tmp_path / "face.obj"
    trimesh.Trimesh(face.vertices, face.faces, process=False).export(mesh)
    lm = tmp_path / "face.landmarks.txt"
    lm.write_text("\n".join(str(v) for v in face.landmark_vertices) + "\n")
    return mesh, lm


def test_bake_command_with_user_mesh(tmp_path, monkeypatch):
    """The whole command without any model download: a user mesh as the generic shape."""
    monkeypatch.setenv("FACESYNTH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FACESYNTH_MIRROR", "http://127.0.0.1:9/")  # any download attempt fails
    mesh, lm = _user_mesh(tmp_path)
    out = tmp_path / "tables"
    sets = [f"bake.mesh={mesh}", f"bake.landmarks={lm}", "bake.poses=[[0,0,0],[40,0,0],[75,0,0],[30,15,0]]"]
    cfg = config.load_config(bake.SCHEMA, None, sets, {"io": {"out": str(out)}})
    r = bake.run(cfg, progress=False)
    assert r["tables"] == r["baked"] == 4 and r["skipped"] == 0
    entries = load_index(out)
    assert [e["file"] for e in entries] == ["shape00_yaw00_pitch00.npz", "shape00_yaw40_pitch00.npz",
                                            "shape00_yaw75_pitch00.npz", "shape00_yaw30_pitch15.npz"]
    idx = json.loads((out / "index.json").read_text())
    for e in entries:
        t = LookupTable.load(out / e["file"])
        assert (t.yaw, t.pitch, t.roll, t.shape_index) == (e["yaw"], e["pitch"], e["roll"], e["shape_index"])
        assert t.meta["config_hash"] == idx["config_hash"] and len(t.meta["model_sha256"]) == 64
        assert_reprojection(t, borrowed=side_of_head(t) if t.yaw >= cfg["bake"]["head_side_from"] else None)
        assert (out / e["preview"]).stat().st_size > 1000
    assert (out / "contact_sheet.png").stat().st_size > 5000
    assert Path(r["meshes"], "shape00.ply").exists()
    assert not list(out.rglob(".tmp-*"))
    # an identical second run keeps every table; a changed setting rebakes them
    mtime = (out / entries[0]["file"]).stat().st_mtime_ns
    r2 = bake.run(cfg, progress=False)
    assert r2["skipped"] == 4 and r2["baked"] == 0
    assert (out / entries[0]["file"]).stat().st_mtime_ns == mtime
    (out / entries[1]["file"]).write_bytes(b"truncated")
    assert bake.run(cfg, progress=False)["baked"] == 1
    cfg["bake"]["focal"] = 700.0
    assert bake.run(cfg, progress=False)["baked"] == 4
    # a mesh needs its landmark file
    cfg["bake"]["landmarks"] = None
    with pytest.raises(ConfigError, match="bake.landmarks"):
        bake.run(cfg, progress=False)


@pytest.fixture(scope="module")
def default_bake(tmp_path_factory):
    """The full default bake (10 SFM shapes x 5 poses at 224^2) from the shared mirror."""
    from conftest import SFM_MIRROR

    if not (SFM_MIRROR / "sfm_shape_3448.bin").exists():
        pytest.skip(f"Surrey Face Model mirror not found at {SFM_MIRROR}")
    tmp = tmp_path_factory.mktemp("default_bake")
    mp = pytest.MonkeyPatch()
    mp.setenv("FACESYNTH_MIRROR", str(SFM_MIRROR))
    mp.setenv("FACESYNTH_CACHE", str(tmp / "cache"))
    try:
        cfg = config.load_config(bake.SCHEMA, Path(__file__).parents[1] / "configs" / "bake.yaml", [],
                                 {"io": {"out": str(tmp / "tables")}})
        assert cfg["bake"] == config.defaults(bake.SCHEMA)["bake"]  # the shipped config is the default
        result = bake.run(cfg, progress=False)
        yield tmp / "tables", result, cfg
    finally:
        mp.undo()


def test_default_bake_of_the_sfm(default_bake):
    out, result, _ = default_bake
    assert result["tables"] == result["baked"] == 50
    entries = load_index(out)
    assert len(entries) == 50 and len({e["file"] for e in entries}) == 50
    assert sorted({e["shape_index"] for e in entries}) == list(range(10))
    assert sorted({e["yaw"] for e in entries}) == DEFAULT_YAWS
    for e in entries:
        assert (out / e["file"]).exists() and (out / e["preview"]).exists()
    assert (out / "contact_sheet.png").exists()
    t = LookupTable.load(out / "shape03_yaw40_pitch00.npz")
    from facesynth import model

    assert t.meta["model_sha256"] == model.SHA256[model.MODEL_FILE]
    assert set(np.unique(t.region)) == {REGION_FACE, REGION_HEAD, REGION_BACK_PLANE}  # no side plane at 40
    t = LookupTable.load(out / "shape03_yaw75_pitch00.npz")
    assert set(np.unique(t.region)) == {REGION_FACE, REGION_HEAD, REGION_BACK_PLANE, REGION_SIDE_PLANE}


def test_default_tables_reproject_and_see_the_right_landmarks(default_bake):
    out, _, cfg = default_bake
    frontal = {e["shape_index"]: LookupTable.load(out / e["file"]) for e in load_index(out) if e["yaw"] == 0}
    for e in load_index(out):
        t = LookupTable.load(out / e["file"])
        borrowed = None
        if e["yaw"] >= cfg["bake"]["head_side_from"] and cfg["bake"]["head_side"] > 0:
            # bake.head_side: the side of the head behind the face shows points the frontal view sees
            borrowed = side_of_head(t)
            off_ray = np.hypot(*(project(t, t.U[borrowed]) - np.argwhere(borrowed)[:, ::-1]).T) > 0.5
            assert off_ray.mean() > 0.5  # most of that band is borrowed
            f = frontal[e["shape_index"]]
            xy = np.round(project(f, t.U[borrowed][off_ray])).astype(int)
            assert np.isin(f.region[xy[:, 1], xy[:, 0]], (REGION_FACE, REGION_HEAD)).mean() > 0.98
        assert_reprojection(t, borrowed=borrowed)
        assert_visibility(t)
        assert_nose_tip_seen(t)
        assert t.eye_mask.any() and (t.region[t.eye_mask] == REGION_FACE).all()


def test_default_tables_depth_order(default_bake):
    """Depth ordering on a real (stitched SFM) head, every default pose."""
    out, _, cfg = default_bake
    from facesynth import model

    shape = model.sfm_shapes(cfg["bake"]["shapes"], cfg["bake"]["spread"], cfg["bake"]["components"])[7]
    scene, _ = bake.scene_from_shape(shape)
    for yaw in DEFAULT_YAWS:
        t = LookupTable.load(out / f"shape07_yaw{yaw:02d}_pitch00.npz")
        assert_depth_order(scene, t)


def test_face_labels_by_majority_clean_the_belt_edge_and_keep_the_profile():
    """Where the face lies on the head (the blending belt's outer edge, seen at a grazing
    angle) rays hit either surface: speckled face/head labels, a jagged boundary on the turned
    views. `tidy_face_region` labels each face/head pixel by the majority of the face and head
    pixels around it; the background does not vote, so the face's profile against the
    background (a nose tip, a chin) stays face."""
    from facesynth.bake.scene import tidy_face_region

    region = np.full((40, 60), REGION_BACK_PLANE, np.uint8)
    region[5:35, 5:30] = REGION_HEAD
    region[5:35, 30:50] = REGION_FACE
    region[20, 50] = REGION_FACE  # a one-pixel nose tip on the profile
    rng = np.random.default_rng(0)
    speckle = rng.random((40, 60)) < 0.15
    region[speckle & (region == REGION_HEAD) & (np.arange(60)[None, :] >= 24)] = REGION_FACE  # fighting at the edge
    region[speckle & (region == REGION_FACE) & (np.arange(60)[None, :] < 36)] = REGION_HEAD
    out = tidy_face_region(region)
    assert (out[5:35, 5:29] == REGION_HEAD).all() and (out[5:35, 31:50] == REGION_FACE).all()
    assert out[20, 50] == REGION_FACE and out[5, 49] == REGION_FACE  # the profile and its corner stay face
    assert np.array_equal(out == REGION_BACK_PLANE, region == REGION_BACK_PLANE)  # only face/head relabelled


def test_default_tables_region_shares_and_depth_layout(default_bake):
    """The context of the default bake (issue 13): one back plane parallel to the frontal image
    plane, through the head ~12 cm behind the nose tip; a side plane only on the 75 deg view; a
    head outline with hair volume. So a later change cannot bring the streaks back unnoticed."""
    out, _, _ = default_bake
    for e in load_index(out):
        t = LookupTable.load(out / e["file"])
        share = np.bincount(t.region.ravel(), minlength=5) / t.region.size
        assert share[REGION_NONE] == 0  # every pixel sees something
        face = (t.region == REGION_FACE).astype(np.uint8)
        assert cv2.connectedComponents(face, connectivity=4)[0] == 2, t.name  # one face, no speckles beside it
        if t.yaw < 55:
            assert share[REGION_SIDE_PLANE] <= 0.15, f"{t.name}: {share[REGION_SIDE_PLANE]:.0%} side plane"
        if t.yaw < 60:
            assert share[REGION_SIDE_PLANE] == 0 and share[REGION_BACK_PLANE] > 0.45
        else:
            assert 0.2 < share[REGION_SIDE_PLANE] < 0.6 and share[REGION_FACE] > 0.12
        back = t.U[t.region == REGION_BACK_PLANE].astype(np.float64)
        assert np.ptp(back[:, 2]) < 1e-3  # one plane at a constant depth ...
        assert np.allclose(t.normal[t.region == REGION_BACK_PLANE], [0, 0, 1], atol=1e-5)  # ... facing a frontal photo
        z = back[0, 2]
        assert 100 < t.landmarks3d[30, 2] - z < 150  # behind the nose tip (the paper's tables: 122 mm)
        face = t.U[t.region == REGION_FACE]
        assert face[:, 2].min() > z  # behind the face ...
        head = t.U[t.region == REGION_HEAD]
        assert (np.abs(head[:, 2] - z) < 3.0).any()  # ... and through the head
        if t.yaw >= 60:  # folded forward at half the yaw, beyond the head on the far side
            n = t.normal[t.region == REGION_SIDE_PLANE]
            beta = np.radians(t.yaw / 2)
            assert np.allclose(n, [-np.sin(beta), 0, np.cos(beta)], atol=1e-5)
        if t.yaw == 0:  # the outline includes the hair volume (mean LFW head with hair: 1.9 d wide)
            q = project(t, t.landmarks3d[[36, 45]])
            d = float(np.hypot(*(q[1] - q[0])))
            row = np.isin(t.region[int(round(q[:, 1].mean()))], (REGION_FACE, REGION_HEAD))
            cols = np.flatnonzero(row)
            assert 1.75 * d < cols.max() - cols.min() + 1 < 2.1 * d
            top = np.flatnonzero(np.isin(t.region, (REGION_FACE, REGION_HEAD)).any(1)).min()
            assert 1.1 * d < q[:, 1].mean() - top < 1.45 * d
