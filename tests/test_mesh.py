"""core.mesh: point clouds from depth, plane patches, icospheres and boxes as arrays, checked
against the primitives' own geometry and against trimesh (an independent mesh library)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.camera import CameraModel, Distortion
from core.mesh import (
    TriangleMesh,
    cloud_from_depth,
    cuboid_mesh,
    frame_primitive_mesh,
    icosphere,
    plane_patch_mesh,
    plane_support_mask,
    primitive_mesh,
    sphere_mesh,
)
from core.pointcloud import depth_from_primitives
from core.primitives import Cuboid, Plane, Sphere
from core.transforms import rotvec_to_matrix

CAM = CameraModel(160, 120, 140.0, 141.0, 79.3, 60.2,
                  Distortion("brown", (0.12, -0.21, 0.002, -0.001, 0.05)))


def _trimesh(mesh: TriangleMesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(mesh.vertices_m, mesh.faces, process=False)


@pytest.mark.parametrize("s", [0, 1, 3])
def test_icosphere_counts_and_unit_radius(s):
    m = icosphere(s)
    assert len(m.vertices_m) == 10 * 4**s + 2 and len(m.faces) == 20 * 4**s
    assert np.abs(np.linalg.norm(m.vertices_m, axis=1) - 1).max() < 1e-15
    t = _trimesh(m)
    assert t.is_watertight and t.is_winding_consistent and t.volume > 0


def test_sphere_mesh_on_the_sphere_and_outward():
    sphere = Sphere([0.05, -0.02, 0.9], 0.105)
    m = sphere_mesh(sphere, 3)
    dist = np.abs(np.linalg.norm(m.vertices_m - sphere.center_m, axis=1) - sphere.radius_m)
    assert dist.max() < 1e-9
    centroids = m.vertices_m[m.faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", m.face_normals, centroids - sphere.center_m) > 0)
    t = _trimesh(m)
    assert t.is_watertight
    # an inscribed polyhedron: a little less than the sphere's volume, positive (outward)
    assert 0.99 * 4 / 3 * np.pi * 0.105**3 < t.volume < 4 / 3 * np.pi * 0.105**3


def test_cuboid_mesh_on_the_faces_watertight_with_the_volume():
    box = Cuboid([0.02, 0.1, 1.1], rotvec_to_matrix([0.3, -0.5, 0.8]), [0.324, 0.264, 0.1])
    m = cuboid_mesh(box)
    local = box.to_local(m.vertices_m)
    h = box.half_extents
    assert np.all(np.abs(np.abs(local) - h).max(axis=1) < 1e-12)  # every vertex a corner
    # every face lies in one face plane of the box: one local coordinate is ±h on all 3
    for face in m.faces:
        pts = local[face]
        assert any(np.allclose(np.abs(pts[:, k]), h[k]) and np.ptp(pts[:, k]) < 1e-12
                   for k in range(3))
    t = _trimesh(m)
    assert t.is_watertight and t.is_winding_consistent
    assert t.volume == pytest.approx(0.324 * 0.264 * 0.1, rel=1e-12)
    centroids = m.vertices_m[m.faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", m.face_normals, centroids - box.center_m) > 0)


def test_plane_patch_on_the_plane_inside_the_mask_facing_the_camera():
    plane = Plane([0.1, -0.2, 1.0], 1.3)
    mask = np.zeros(CAM.shape, bool)
    mask[20:90, 15:130] = True
    mask[40:50, 60:80] = False  # a hole
    m = plane_patch_mesh(plane, CAM, mask, step_px=2)
    assert np.abs(m.vertices_m @ plane.normal - plane.distance_m).max() < 1e-9
    # the vertices are the rays of grid pixels inside the mask (lens distortion included)
    px = CAM.project(m.vertices_m)
    assert np.abs(px - np.round(px)).max() < 1e-6
    u, v = np.round(px).astype(int).T
    assert mask[v, u].all() and np.all(u % 2 == 0) and np.all(v % 2 == 0)
    assert not np.any((v >= 40) & (v < 50) & (u >= 60) & (u < 80))
    assert np.all(m.face_normals @ plane.normal < -0.999)
    # the grid cells of the mask: 35 x 57 full cells minus the hole's, two triangles each
    assert len(m.faces) > 2 * 30 * 50
    assert len(np.unique(m.faces)) == len(m.vertices_m)  # no unused vertex


def test_plane_patch_errors():
    plane = Plane([0, 0, 1], 1.0)
    with pytest.raises(ValueError, match="nothing to mesh"):
        plane_patch_mesh(plane, CAM, np.zeros(CAM.shape, bool))
    with pytest.raises(ValueError, match="the mask is 10x10"):
        plane_patch_mesh(plane, CAM, np.ones((10, 10), bool))
    with pytest.raises(ValueError, match="step_px"):
        plane_patch_mesh(plane, CAM, np.ones(CAM.shape, bool), step_px=0)
    with pytest.raises(ValueError, match="give camera and mask"):
        primitive_mesh(plane)
    with pytest.raises(ValueError, match="needs a mask or the frame's depth"):
        frame_primitive_mesh(plane, CAM)


def test_plane_support_mask_picks_the_plane_near_the_depth():
    floor = Plane([0.0, -0.7, -0.7], -0.9)     # d < 0 flips to n = (0, .7, .7), d = 0.9
    wall = Plane([0, 0, 1], 2.0)
    depth = depth_from_primitives(CAM, [floor, wall])
    dist = np.abs(floor.signed_distance(cloud_from_depth(depth, CAM, True)[0]))
    dist = dist.reshape(CAM.shape)
    mask = plane_support_mask(floor, depth, CAM, tolerance_m=0.01)
    assert mask[dist < 1e-9].all()                  # every floor pixel
    assert np.array_equal(mask, dist <= 0.01)       # and the wall's pixels within 1 cm of it
    assert 0 < (mask & (dist > 1e-9)).sum() < 0.05 * mask.sum()
    # a second, disconnected region as close to the plane is left out: the largest one stays
    holed = depth.copy()
    holed[:, 70:74] = np.nan
    split = plane_support_mask(floor, holed, CAM, tolerance_m=0.01)
    assert split.sum() < mask.sum() and (split[:, :70].any() != split[:, 74:].any())
    mesh = frame_primitive_mesh(floor, CAM, depth_m=depth)
    assert np.abs(mesh.vertices_m @ floor.normal - floor.distance_m).max() < 1e-9
    with pytest.raises(ValueError, match=r"no valid depth pixel lies within 0\.01 m"):
        plane_support_mask(Plane([0, 0, 1], 5.0), depth, CAM, tolerance_m=0.01)
    with pytest.raises(ValueError, match="tolerance_m"):
        plane_support_mask(floor, depth, CAM, tolerance_m=0)


def test_cloud_from_depth_valid_and_organized():
    depth = np.full(CAM.shape, 1.5)
    depth[5, 7] = np.nan
    depth[9, 100] = 0.0
    pts, index = cloud_from_depth(depth, CAM)
    assert len(pts) == CAM.width * CAM.height - 2 and index[0] == 0
    assert 5 * CAM.width + 7 not in index and 9 * CAM.width + 100 not in index
    assert np.allclose(pts[:, 2], 1.5)
    u, v = index % CAM.width, index // CAM.width
    assert np.abs(CAM.project(pts) - np.stack([u, v], axis=1)).max() < 1e-6
    org, index = cloud_from_depth(depth, CAM, organized=True)
    assert org.shape == (CAM.width * CAM.height, 3) and np.array_equal(index, np.arange(len(org)))
    assert np.isnan(org[5 * CAM.width + 7]).all()


def test_mesh_validation():
    with pytest.raises(ValueError, match="index vertices that do not exist"):
        TriangleMesh(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(ValueError, match=r"\(V, 3\)"):
        TriangleMesh(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="subdivisions"):
        icosphere(9)
    with pytest.raises(TypeError, match="not a primitive"):
        primitive_mesh("sphere")
