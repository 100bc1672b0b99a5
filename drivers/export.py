"""Point clouds and meshes as files other tools read: PLY (``plyfile``) and OBJ (``trimesh``).

Both are written atomically (``drivers.storage.atomic_write_bytes``).

Point-cloud PLY: one ``vertex`` element with ``x``, ``y``, ``z`` (float32,
metres, camera frame) and, when given, ``intensity`` (float32, the raw IR
count — PCL's ``PointXYZI`` name). An organised cloud keeps every pixel in
row-major order (NaN coordinates where the depth is invalid) and records its
layout as ``obj_info width W`` / ``obj_info height H`` lines.

Meshes: ``.ply`` (binary little-endian, float64 ``x y z``, a ``face`` element of
``vertex_indices``; written with ``plyfile`` because trimesh's PLY writer rounds
vertices to float32) or ``.obj`` (``trimesh``, 17 significant digits), chosen by the
file name.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import trimesh
from plyfile import PlyData, PlyElement

from core.mesh import TriangleMesh
from drivers.storage import atomic_write_bytes

__all__ = ["MESH_SUFFIXES", "write_mesh", "write_point_cloud_ply"]

MESH_SUFFIXES = (".ply", ".obj")


def write_point_cloud_ply(path: str | os.PathLike, points_m: np.ndarray,
                          intensity: np.ndarray | None = None, *,
                          organized_shape: tuple[int, int] | None = None,
                          ascii: bool = False, comments: tuple[str, ...] = ()) -> Path:
    """Write ``points_m`` ``(N, 3)`` (and ``intensity`` ``(N,)``) as a PLY point cloud.

    ``organized_shape`` ``(H, W)`` (with ``N = H * W``) adds the ``obj_info``
    lines of the image layout. Binary little-endian unless ``ascii``.
    """
    points = np.asarray(points_m, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_m must be (N, 3), got {points.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if intensity is not None:
        intensity = np.asarray(intensity).reshape(-1)
        if intensity.shape[0] != points.shape[0]:
            raise ValueError(f"intensity has {intensity.shape[0]} values for "
                             f"{points.shape[0]} points")
        fields.append(("intensity", "<f4"))
    vertex = np.empty(points.shape[0], dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = points[:, 0], points[:, 1], points[:, 2]
    if intensity is not None:
        vertex["intensity"] = intensity
    obj_info: list[str] = []
    if organized_shape is not None:
        h, w = (int(n) for n in organized_shape)
        if h * w != points.shape[0]:
            raise ValueError(f"an organised {w}x{h} cloud needs {h * w} points, got "
                             f"{points.shape[0]}")
        obj_info = [f"width {w}", f"height {h}"]
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=ascii,
                  byte_order="<", comments=list(comments), obj_info=obj_info)
    buf = io.BytesIO()
    ply.write(buf)
    return atomic_write_bytes(path, buf.getvalue())


def write_mesh(path: str | os.PathLike, mesh: TriangleMesh, suffix: str | None = None) -> Path:
    """Write a triangle mesh as ``.ply`` (binary) or ``.obj``, told by ``suffix`` (default the
    name's suffix)."""
    path = Path(path)
    suffix = (path.suffix if suffix is None else suffix).lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: a mesh file must end in .ply or .obj, got {suffix!r}")
    if suffix == ".obj":
        tm = trimesh.Trimesh(vertices=mesh.vertices_m, faces=mesh.faces, process=False)
        # 17 digits keep float64 exactly (trimesh's default is 8 decimals)
        text = trimesh.exchange.obj.export_obj(tm, include_normals=False, digits=17,
                                                header="slcapture")
        return atomic_write_bytes(path, text.encode("utf-8"))
    # PLY through plyfile: trimesh writes float32 vertices (5e-8 m off at 1 m); doubles here
    vertex = np.empty(len(mesh.vertices_m), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    vertex["x"], vertex["y"], vertex["z"] = mesh.vertices_m.T
    face = np.empty(len(mesh.faces), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = mesh.faces
    ply = PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")],
                  byte_order="<", comments=["slcapture primitive mesh, camera frame, metres"])
    buf = io.BytesIO()
    ply.write(buf)
    return atomic_write_bytes(path, buf.getvalue())
