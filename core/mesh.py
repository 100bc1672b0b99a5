"""Point clouds and triangle meshes of the primitives, as arrays (the files are written in
``drivers.export``).

All geometry is in the camera frame (x right, y down, z forward, metres):

- ``cloud_from_depth``: a depth image → its points (rays through the pixel
  centres, lens distortion undone with the camera model, times the depth), the
  valid pixels only or every pixel in image order (``organized``).
- ``plane_support_mask``: the pixels a plane stands for in a frame, when no
  mask is given: valid depth within a tolerance of the plane, largest
  connected region.
- ``plane_patch_mesh``: the plane clipped to a pixel mask — a grid of the
  mask's pixel rays (every ``step_px``-th pixel) intersected with the plane,
  two triangles per grid cell inside the mask, one where three of its corners
  are. Every vertex is an exact ray–plane intersection.
- ``sphere_mesh``: a subdivided icosahedron (icosphere) scaled onto the
  sphere; ``cuboid_mesh``: the box's 8 corners and 12 triangles.

Triangles are wound counter-clockwise seen from outside (outward normals by
the right-hand rule); a plane patch faces the camera (normal ``-n``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.camera import CameraModel
from core.pointcloud import cached_ray_image, points_from_depth
from core.primitives import Cuboid, Plane, Primitive, Sphere

__all__ = [
    "TriangleMesh",
    "cloud_from_depth",
    "cuboid_mesh",
    "frame_primitive_mesh",
    "icosphere",
    "plane_patch_mesh",
    "plane_support_mask",
    "primitive_mesh",
    "sphere_mesh",
]


@dataclass(frozen=True)
class TriangleMesh:
    """``vertices_m`` ``(V, 3)`` float64 in the camera frame, ``faces`` ``(F, 3)`` int64
    indices into the vertices (counter-clockwise seen from outside)."""

    vertices_m: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_m, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"a mesh needs (V, 3) vertices and (F, 3) faces, got {v.shape}, "
                             f"{f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("mesh faces index vertices that do not exist")
        object.__setattr__(self, "vertices_m", v)
        object.__setattr__(self, "faces", f)

    @property
    def face_normals(self) -> np.ndarray:
        """Unit normals ``(F, 3)`` by the right-hand rule of each face's winding."""
        a, b, c = (self.vertices_m[self.faces[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        return n / np.linalg.norm(n, axis=1, keepdims=True)


# -- point clouds -------------------------------------------------------------------------------


def cloud_from_depth(depth_m: np.ndarray, camera: CameraModel,
                     organized: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(H, W)`` (metres, NaN or 0 = invalid) → points ``(N, 3)`` and their flat pixel
    indices ``(N,)`` (``v * W + u``).

    Without ``organized`` only the valid pixels, in row-major order; with it every
    pixel (``N = H * W``), NaN points where the depth is invalid.
    """
    points, valid = points_from_depth(depth_m, camera)
    flat = points.reshape(-1, 3)
    if organized:
        return flat, np.arange(flat.shape[0])
    index = np.flatnonzero(valid.reshape(-1))
    return flat[index], index


# -- planes -------------------------------------------------------------------------------------


def plane_support_mask(plane: Plane, depth_m: np.ndarray, camera: CameraModel,
                       tolerance_m: float = 0.02) -> np.ndarray:
    """The pixels ``(H, W)`` bool of a frame that show ``plane``: valid depth whose point lies
    within ``tolerance_m`` of it, the largest 8-connected region of those.

    Raises ``ValueError`` when no valid depth pixel is that close to the plane.
    """
    if not tolerance_m > 0:
        raise ValueError(f"tolerance_m must be positive, got {tolerance_m}")
    points, valid = points_from_depth(depth_m, camera)
    with np.errstate(invalid="ignore"):
        near = valid & (np.abs(plane.signed_distance(points)) <= tolerance_m)
    if not near.any():
        raise ValueError(
            f"no valid depth pixel lies within {tolerance_m} m of the plane "
            f"(normal {np.round(plane.normal, 4).tolist()}, distance {plane.distance_m:.4f} m)"
        )
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(near.astype(np.uint8),
                                                                  connectivity=8)
    largest = 1 + int(np.argmax(stats[1:n_labels, cv2.CC_STAT_AREA]))
    return labels == largest


def plane_patch_mesh(plane: Plane, camera: CameraModel, mask: np.ndarray,
                     step_px: int = 4) -> TriangleMesh:
    """The plane clipped to ``mask`` ``(H, W)`` bool as a triangle mesh facing the camera.

    Vertices are the intersections of the rays through every ``step_px``-th
    pixel centre (rows and columns from 0) inside the mask with the plane;
    pixels whose ray misses the plane (behind the camera) are left out. Raises
    ``ValueError`` when no grid cell of the mask has three usable corners.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != camera.shape:
        raise ValueError(f"the mask is {mask.shape[1]}x{mask.shape[0]} but the camera is "
                         f"{camera.width}x{camera.height}")
    step = int(step_px)
    if step < 1:
        raise ValueError(f"step_px must be at least 1, got {step_px}")
    rays = cached_ray_image(camera)[::step, ::step]
    t, _ = plane.intersect(np.zeros(3), rays)
    usable = mask[::step, ::step] & np.isfinite(t)
    gh, gw = usable.shape
    ids = np.full((gh, gw), -1, dtype=np.int64)
    ids[usable] = np.arange(int(usable.sum()))
    vertices = rays[usable] * t[usable][:, None]
    a, b = ids[:-1, :-1], ids[:-1, 1:]      # (i, j), (i, j+1)
    c, d = ids[1:, :-1], ids[1:, 1:]        # (i+1, j), (i+1, j+1)
    # a cell splits along its b–c diagonal: triangles (a, c, b) and (b, c, d); with one corner
    # missing the cell keeps the triangle of the other three
    quads = np.stack([a, b, c, d], axis=-1).reshape(-1, 4)
    have = quads >= 0
    tri = []
    full = have.all(axis=1)
    tri.append(quads[full][:, [0, 2, 1]])
    tri.append(quads[full][:, [1, 2, 3]])
    three = have.sum(axis=1) == 3
    for missing, order in ((0, [1, 2, 3]), (1, [0, 2, 3]), (2, [0, 3, 1]), (3, [0, 2, 1])):
        sel = three & ~have[:, missing]
        tri.append(quads[sel][:, order])
    faces = np.concatenate(tri, axis=0)
    if len(faces) == 0:
        raise ValueError(
            f"the plane's mask holds no {step}-pixel grid cell with three pixels whose rays hit "
            "the plane: nothing to mesh (a larger mask or a smaller step)"
        )
    mesh = _orient(TriangleMesh(vertices, faces), lambda centroids: -plane.normal)
    return _drop_unused(mesh)


# -- spheres and cuboids ------------------------------------------------------------------------


def icosphere(subdivisions: int = 3) -> TriangleMesh:
    """The unit icosphere at the origin: an icosahedron whose faces are split in four
    ``subdivisions`` times, new vertices pushed onto the sphere
    (``10 * 4**s + 2`` vertices, ``20 * 4**s`` faces)."""
    if not 0 <= int(subdivisions) <= 7:
        raise ValueError(f"subdivisions must be 0-7, got {subdivisions}")
    p = (1.0 + np.sqrt(5.0)) / 2.0
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0],
                  [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                  [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                  [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(int(subdivisions)):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        mid = v[unique[:, 0]] + v[unique[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(v) + inverse.reshape(3, -1).T   # midpoints of edges (0,1), (1,2), (2,0)
        v = np.concatenate([v, mid])
        f = np.concatenate([
            np.stack([f[:, 0], m[:, 0], m[:, 2]], axis=1),
            np.stack([f[:, 1], m[:, 1], m[:, 0]], axis=1),
            np.stack([f[:, 2], m[:, 2], m[:, 1]], axis=1),
            m,
        ])
    return _orient(TriangleMesh(v, f), lambda centroids: centroids)


def sphere_mesh(sphere: Sphere, subdivisions: int = 3) -> TriangleMesh:
    """The sphere as an icosphere (outward faces); every vertex at ``radius_m`` from the centre."""
    unit = icosphere(subdivisions)
    return TriangleMesh(sphere.center_m + sphere.radius_m * unit.vertices_m, unit.faces)


# the 6 faces of a box whose corner i has local signs ((i >> 2) & 1, (i >> 1) & 1, i & 1)
# (Cuboid.corners' order), two triangles each
_BOX_FACES = np.array([
    [0, 1, 3], [0, 3, 2],   # x = -h
    [4, 6, 7], [4, 7, 5],   # x = +h
    [0, 4, 5], [0, 5, 1],   # y = -h
    [2, 3, 7], [2, 7, 6],   # y = +h
    [0, 2, 6], [0, 6, 4],   # z = -h
    [1, 5, 7], [1, 7, 3],   # z = +h
], dtype=np.int64)


def cuboid_mesh(cuboid: Cuboid) -> TriangleMesh:
    """The box as 8 corners and 12 outward triangles."""
    mesh = TriangleMesh(cuboid.corners(), _BOX_FACES)
    return _orient(mesh, lambda centroids: centroids - cuboid.center_m)


def primitive_mesh(primitive: Primitive, *, camera: CameraModel | None = None,
                   mask: np.ndarray | None = None, step_px: int = 4,
                   subdivisions: int = 3) -> TriangleMesh:
    """The mesh of any primitive; a plane needs the ``camera`` and its pixel ``mask``."""
    if isinstance(primitive, Plane):
        if camera is None or mask is None:
            raise ValueError("a plane is meshed as the patch of its mask: give camera and mask")
        return plane_patch_mesh(primitive, camera, mask, step_px)
    if isinstance(primitive, Sphere):
        return sphere_mesh(primitive, subdivisions)
    if isinstance(primitive, Cuboid):
        return cuboid_mesh(primitive)
    raise TypeError(f"not a primitive: {type(primitive).__name__}")


def frame_primitive_mesh(primitive: Primitive, camera: CameraModel, *,
                         depth_m: np.ndarray | None = None, mask: np.ndarray | None = None,
                         tolerance_m: float = 0.02, step_px: int = 4,
                         subdivisions: int = 3) -> TriangleMesh:
    """The mesh of a primitive seen in a frame: a plane clipped to ``mask`` or, without one,
    to ``plane_support_mask`` of the frame's ``depth_m``; spheres and cuboids whole."""
    if isinstance(primitive, Plane) and mask is None:
        if depth_m is None:
            raise ValueError("a plane patch needs a mask or the frame's depth to clip it to")
        mask = plane_support_mask(primitive, depth_m, camera, tolerance_m)
    return primitive_mesh(primitive, camera=camera, mask=mask, step_px=step_px,
                          subdivisions=subdivisions)


# -- helpers ------------------------------------------------------------------------------------


def _orient(mesh: TriangleMesh, outward) -> TriangleMesh:
    """Flip the faces whose right-hand normal points against ``outward(centroids)``."""
    if len(mesh.faces) == 0:
        return mesh
    centroids = mesh.vertices_m[mesh.faces].mean(axis=1)
    want = np.broadcast_to(outward(centroids), centroids.shape)
    flip = np.einsum("ij,ij->i", mesh.face_normals, want) < 0
    faces = mesh.faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return TriangleMesh(mesh.vertices_m, faces)


def _drop_unused(mesh: TriangleMesh) -> TriangleMesh:
    used = np.unique(mesh.faces)
    remap = np.full(len(mesh.vertices_m), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return TriangleMesh(mesh.vertices_m[used], remap[mesh.faces])
