"""Generic head: mesh utilities, head fitted to the face, soft boundary blending (no gap, no
fold), face cut-out, background planes, PLY export — on the synthetic face and on SFM shapes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from facesynth.bake import head
from facesynth.bake.mesh import REGION_COLORS, write_ply
from synthetic import synthetic_face
from facesynth.tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_SIDE_PLANE


@pytest.fixture
def sfm_faces(sfm_env):
    from facesynth import model

    return model.sfm_shapes(10)


def test_boundary_loops_and_hole_filling(sfm_env):
    from facesynth import model

    m = model.load_sfm()
    loops = head.boundary_loops(m.faces)
    assert [len(x) for x in loops] == [112, 48]  # outer face outline, open mouth
    V, F = head.fill_holes(m.mean, m.faces, loops[1:])
    assert len(head.boundary_loops(F)) == 1
    mesh = trimesh.Trimesh(V, F, process=False)
    assert mesh.is_winding_consistent


def test_closest_points_match_brute_force():
    rng = np.random.default_rng(1)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    pts = rng.normal(size=(200, 3)) * 40
    P, d, tri = head.closest_points(sphere, pts)
    brute = trimesh.triangles.closest_point(sphere.triangles[None].repeat(len(pts), 0).reshape(-1, 3, 3),
                                            np.repeat(pts, len(sphere.faces), 0))
    bd = np.linalg.norm(brute - np.repeat(pts, len(sphere.faces), 0), axis=1).reshape(len(pts), -1).min(1)
    assert np.allclose(d, bd, atol=1e-9)
    assert np.allclose(np.linalg.norm(P - pts, axis=1), d)


def _check_seam(shape, ears: bool = False):
    asm = head.assemble(shape.vertices, shape.faces, ears=ears, landmark_vertices=shape.landmark_vertices)
    F = shape.faces
    B = asm.face_vertices[asm.boundary]
    # no gap: after blending the face boundary lies on the head surface
    _, gap, _ = head.closest_points(asm.head, B)
    assert gap.max() < 1e-6
    # the head was fitted to the face before blending (so the belt bends little)
    _, before, _ = head.closest_points(asm.head, shape.vertices[asm.boundary])
    assert before.max() < 2.0
    # weights: 0 on the boundary, 1 beyond the belt radius, Eq. 3 in between
    d, _ = cKDTree(head.densify(shape.vertices[asm.boundary], 0.5)).query(shape.vertices)
    d[asm.boundary] = 0
    assert np.all(asm.belt_weight[asm.boundary] == 0)
    assert np.all(asm.belt_weight[d >= head.BELT_RADIUS] == 1)
    inside = d < head.BELT_RADIUS
    assert np.allclose(asm.belt_weight[inside], 0.5 - 0.5 * np.cos(np.pi * d[inside] / head.BELT_RADIUS))
    assert np.array_equal(asm.face_vertices[~inside], shape.vertices[~inside])
    # no fold: triangles keep their orientation; at most a few sub-mm slivers right at the
    # seam (where the SFM's chin underside meets the neck at a steep angle) may turn over
    tri0, tri1 = shape.vertices[F], asm.face_vertices[F]
    c0 = np.cross(tri0[:, 1] - tri0[:, 0], tri0[:, 2] - tri0[:, 0])
    c1 = np.cross(tri1[:, 1] - tri1[:, 0], tri1[:, 2] - tri1[:, 0])
    flipped = (c0 * c1).sum(1) < 0
    belt_tris = inside[F].any(1)
    area0 = 0.5 * np.linalg.norm(c0, axis=1)
    assert area0[flipped].sum() < 1e-3 * area0[belt_tris].sum()
    assert not (flipped & (d[F] > 1.0).all(1)).any()
    # the face meets the head with consistent normals along the seam (area-weighted)
    seam = np.isin(F, asm.boundary).any(1) & (area0 > 1.0)
    n1 = c1[seam] / np.linalg.norm(c1[seam], axis=1, keepdims=True)
    _, _, ti = head.closest_points(asm.head, tri1[seam].mean(1))
    agree = (asm.head.face_normals[ti] * n1).sum(1)
    assert np.percentile(agree, 5) > 0.8 and agree.min() > -0.5
    # no hole: rays from outside towards each seam point hit the surface right there
    mesh = trimesh.Trimesh(asm.mesh.vertices, asm.mesh.faces[asm.tri_region <= REGION_HEAD], process=False)
    _, _, ti = head.closest_points(asm.head, B)
    n = asm.head.face_normals[ti]
    origins = B + 40.0 * n
    loc, ray, _ = mesh.ray.intersects_location(origins, -n, multiple_hits=False)
    assert len(np.unique(ray)) == len(B)
    assert np.linalg.norm(loc - B[ray], axis=1).max() < 1.0
    return asm


def test_seam_synthetic_face():
    asm = _check_seam(synthetic_face())
    assert (asm.tri_region == REGION_FACE).sum() == len(synthetic_face().faces)


def test_seam_sfm_shapes(sfm_faces):
    for shape in sfm_faces:
        _check_seam(shape)


def test_head_is_cut_where_the_face_is():
    face = synthetic_face()
    asm = head.assemble(face.vertices, face.faces, ears=True, landmark_vertices=face.landmark_vertices)
    m = asm.mesh
    # ray from the front at the nose tip and the eyes hits the face first, and the head behind
    # the face was removed (only the back of the skull remains on that line)
    L = face.landmarks3d
    for p in L[[30, 36, 45, 48]]:
        o = np.array([p[0], p[1], 500.0])
        loc, _, tri = m.ray.intersects_location([o], [[0, 0, -1.0]], multiple_hits=True)
        order = np.argsort(-loc[:, 2])
        regions = asm.tri_region[tri[order]]
        assert regions[0] == REGION_FACE
        assert (loc[order][regions == REGION_HEAD][:, 2] < -150).all()
    parts = np.bincount(asm.tri_region, minlength=5)
    # the assembly holds the frontal background: the back plane alone
    assert parts[REGION_HEAD] > 1000 and parts[REGION_BACK_PLANE] == 2 and parts[REGION_SIDE_PLANE] == 0


def test_head_is_sized_to_the_face(sfm_faces):
    for shape in sfm_faces[:3]:
        loops = head.boundary_loops(shape.faces)
        size = head.head_size(shape.vertices, loops[0])
        width = np.ptp(shape.vertices[:, 0]) / 2
        assert 0.95 * width < size.width - head.HAIR < 1.1 * width  # the skull; hair around it
        assert np.isclose(head.head_size(shape.vertices, loops[0], hair=0.0).width, size.width - head.HAIR)
        # head length ~17-20 cm (the full dome meets the forehead with a shorter front radius)
        assert 160 < size.front + size.back < 230
        assert size.y_top > shape.vertices[:, 1].max() + 30
        assert size.neck_front < size.front


def test_planes_and_face_context():
    face = synthetic_face()
    asm = head.assemble(face.vertices, face.faces)
    m = asm.mesh
    body = m.vertices[np.unique(m.faces[asm.tri_region <= REGION_HEAD])]
    back = m.triangles[asm.tri_region == REGION_BACK_PLANE].reshape(-1, 3)
    # one back plane facing the frontal camera, behind the face but through the head
    assert np.ptp(back[:, 2]) == 0 and back[0, 2] < face.vertices[:, 2].min() and back[0, 2] > body[:, 2].min()
    assert np.allclose(m.face_normals[asm.tri_region == REGION_BACK_PLANE], [0, 0, 1])
    assert (asm.tri_region != REGION_SIDE_PLANE).all()
    # no part of the head in front of the plane sticks out of its outline on the plane
    lo, hi = asm.head.bounds
    front = asm.head.vertices[asm.head.vertices[:, 2] >= back[0, 2]]
    section = asm.head.vertices[np.abs(asm.head.vertices[:, 2] - back[0, 2]) < 3.0]
    assert front[:, 0].max() < section[:, 0].max() + 1.0 and front[:, 0].min() > section[:, 0].min() - 1.0
    bg = asm.background
    for yaw in (0, 22, 40, 55):
        assert bg.planes(yaw)[2].tolist() == [REGION_BACK_PLANE] * 2
    # turned far enough, a side plane folds forward on the far side at half the yaw
    for yaw, sign in ((75, 1.0), (-75, -1.0)):
        V, F, R = bg.planes(yaw)
        n = trimesh.Trimesh(V, F, process=False).face_normals[R == REGION_SIDE_PLANE]
        beta = np.radians(37.5)
        assert np.allclose(n, [-sign * np.sin(beta), 0, np.cos(beta)])
        side = V[np.unique(F[R == REGION_SIDE_PLANE])]
        assert (sign * side[:, 0] > sign * (body[:, 0].max() if sign > 0 else body[:, 0].min())).all()
    only = head.assemble(face.vertices, face.faces, context="face")
    assert set(np.unique(only.tri_region)) == {REGION_FACE} and only.head is None and only.background is None
    with pytest.raises(ValueError):
        head.assemble(face.vertices, face.faces, context="room")


def test_closed_mesh_is_used_as_a_whole_head():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=90.0)
    asm = head.assemble(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    assert (asm.tri_region[: len(sphere.faces)] == REGION_HEAD).all()
    assert (asm.tri_region == REGION_BACK_PLANE).sum() == 2


def test_write_ply(tmp_path):
    face = synthetic_face()
    asm = head.assemble(face.vertices, face.faces)
    p = write_ply(tmp_path / "heads" / "shape00.ply", asm.mesh, asm.tri_region)
    back = trimesh.load(p, process=False)
    assert len(back.faces) == len(asm.mesh.faces) and len(back.vertices) == len(asm.mesh.vertices)
    colors = back.visual.face_colors[:, :3]
    assert tuple(colors[0]) == REGION_COLORS[REGION_FACE]
    assert tuple(colors[-1]) == REGION_COLORS[REGION_BACK_PLANE]
