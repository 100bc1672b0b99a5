"""Render README's picture of ``slcapture export``: the point cloud of the fixture box frame with
the refined box mesh in it, read back from the files the commands wrote.

    .venv/bin/python docs/render_export.py [--out docs/export_box.png]

It runs ``slcapture refine --mesh`` and ``slcapture export --ply`` on
``fixtures/recordings/box`` (frame 0, the unit's true calibration), reads the
PLY with ``plyfile`` and the mesh with ``trimesh``, and draws an orthographic
view from above and to the side with OpenCV: points coloured by depth, the box
as translucent green faces with dark edges (painter's order).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import trimesh
from plyfile import PlyData

from core.transforms import rotvec_to_matrix
from slcapture.cli import main

REPO = Path(__file__).resolve().parent.parent


def mesh_up(mesh: trimesh.Trimesh) -> np.ndarray:
    """The box's height axis (its third, shortest extent here), pointing towards the camera."""
    box = trimesh.bounds.oriented_bounds(mesh)[0][:3, :3]
    extents = trimesh.bounds.oriented_bounds(mesh)[1]
    axis = box[int(np.argmin(extents))]
    return -axis if axis[2] > 0 else axis


def render(points: np.ndarray, mesh: trimesh.Trimesh, size=(900, 620)) -> np.ndarray:
    w, h = size
    center = mesh.vertices.mean(axis=0)
    # turn the scene 35 degrees about the floor's normal (the box's height axis), then tilt
    # it 10 degrees further towards a top view
    up = mesh_up(mesh)
    view = rotvec_to_matrix([-0.17, 0.0, 0.0]) @ rotvec_to_matrix(0.6 * up)
    p = (points - center) @ view.T
    v = (mesh.vertices - center) @ view.T
    scale = 0.9 * w / 1.6  # 1.6 m across

    def to_px(q):
        return np.stack([w / 2 + scale * q[:, 0], h / 2 + scale * q[:, 1]], axis=1)
    img = np.full((h, w, 3), 255, np.uint8)
    z = points[:, 2]
    zn = np.clip((z - np.percentile(z, 1)) / (np.ptp(np.percentile(z, [1, 99])) + 1e-9), 0, 1)
    colours = cv2.applyColorMap((255 * (1 - zn)).astype(np.uint8)[:, None],
                                cv2.COLORMAP_VIRIDIS)[:, 0]
    order = np.argsort(-p[:, 2])
    px = np.round(to_px(p[order])).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    img[px[inside, 1], px[inside, 0]] = colours[order][inside]
    faces = mesh.faces[np.argsort(-v[mesh.faces].mean(axis=1)[:, 2])]
    vp = to_px(v)
    for f in faces:
        poly = np.round(vp[f] * 16).astype(np.int32)
        layer = img.copy()
        cv2.fillPoly(layer, [poly], (60, 200, 60), cv2.LINE_AA, shift=4)
        img = cv2.addWeighted(layer, 0.45, img, 0.55, 0)
    # the box's edges: where two faces meet at an angle (not the diagonals of its faces)
    sharp = mesh.face_adjacency_edges[mesh.face_adjacency_angles > 0.1]
    for a, b in sharp:
        cv2.line(img, tuple(np.round(vp[a]).astype(int)), tuple(np.round(vp[b]).astype(int)),
                 (20, 90, 20), 2, cv2.LINE_AA)
    cv2.putText(img, "fixtures/recordings/box frame 0: point cloud (colour = depth) and the "
                     "refined box mesh", (12, h - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (40, 40, 40), 1, cv2.LINE_AA)
    return img


def run(out: Path) -> None:
    rec = REPO / "fixtures" / "recordings" / "box"
    cal = REPO / "fixtures" / "recordings" / "true_calibration" / "calibration.json"
    with tempfile.TemporaryDirectory() as tmp:
        cloud, box = Path(tmp) / "box_cloud.ply", Path(tmp) / "box_mesh.ply"
        assert main(["refine", str(rec), "--frame", "0", "--calibration", str(cal),
                     "--primitive", "cuboid", "--no-progress", "--mesh", str(box)]) == 0
        assert main(["export", str(rec), "--frame", "0", "--ply", str(cloud)]) == 0
        vertex = PlyData.read(str(cloud))["vertex"]
        points = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
        mesh = trimesh.load(box, process=False)
    img = render(points, mesh)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "export_box.png")
    run(ap.parse_args().out)
