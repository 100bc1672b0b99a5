"""``slcapture export`` and ``slcapture refine --mesh``: the PLY point cloud read back with a PLY
parser written here on numpy (not plyfile), the meshes with trimesh's loaders; points checked
against the depth image, mesh vertices against the primitive."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from core.camera import CameraModel, Distortion
from core.pointcloud import depth_from_primitives
from core.primitives import Cuboid, Plane, Sphere
from drivers.base import Frame
from drivers.storage import RecordingWriter, load_recording
from slcapture.cli import main

_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4",
              "uint": "u4", "float": "f4", "double": "f8", "float32": "f4", "float64": "f8"}


def read_ply_vertices(path) -> tuple[dict, np.ndarray]:
    """A PLY file's header lines and its vertex element as a numpy record array (vertex must be
    the first element; scalar properties only)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply"
    fmt = header[1].split()[1]
    props, count, obj_info = [], None, []
    for line in header[2:]:
        words = line.split()
        if words[0] == "element":
            if count is not None:
                break
            assert words[1] == "vertex"
            count = int(words[2])
        elif words[0] == "property":
            assert words[1] != "list"
            props.append((words[2], _PLY_TYPES[words[1]]))
        elif words[0] == "obj_info":
            obj_info.append(" ".join(words[1:]))
    body = data[end:]
    if fmt == "ascii":
        rows = np.loadtxt(body.decode("ascii").splitlines()[:count], ndmin=2)
        out = np.empty(count, dtype=[(n, t) for n, t in props])
        for k, (n, _) in enumerate(props):
            out[n] = rows[:, k]
        return {"format": fmt, "obj_info": obj_info}, out
    assert fmt == "binary_little_endian"
    dtype = np.dtype([(n, "<" + t) for n, t in props])
    return {"format": fmt, "obj_info": obj_info}, np.frombuffer(body, dtype=dtype, count=count)


CAM = CameraModel(120, 90, 110.0, 111.0, 59.6, 44.8,
                  Distortion("brown", (0.1, -0.2, 0.001, 0.002, 0.03)))
SPHERE = Sphere([0.05, 0.0, 0.8], 0.1)
WALL = Plane([0.05, -0.1, 1.0], 1.2)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A distorted camera looking at a sphere before a wall: exact depth in 0.1 mm units with a
    hole of invalid pixels, IR = a ramp."""
    tmp = tmp_path_factory.mktemp("export")
    depth_m = depth_from_primitives(CAM, [SPHERE, WALL])
    depth = np.round(depth_m / 1e-4).astype(np.uint16)
    depth[10:20, 30:50] = 0
    ir = (np.arange(CAM.width * CAM.height) % 1000).reshape(CAM.shape).astype(np.uint16)
    rec = tmp / "rec"
    with RecordingWriter(rec, device={"vendor": "test"}, camera=CAM, depth_unit_m=1e-4) as w:
        w.add(Frame(ir=ir, depth=depth, depth_unit_m=1e-4, device_timestamp_s=0.0,
                    host_monotonic_ns=0, sequence=0, emitter=True, camera=CAM))
        w.add(Frame(ir=ir, depth=None, depth_unit_m=1e-4, device_timestamp_s=0.1,
                    host_monotonic_ns=0, sequence=1, emitter=True, camera=CAM))
    return tmp, rec, depth, ir


def test_point_cloud_against_the_depth(synthetic, capsys):
    tmp, rec, depth, ir = synthetic
    out = tmp / "cloud.ply"
    assert main(["export", str(rec), "--frame", "0", "--ply", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    header, v = read_ply_vertices(out)
    assert header["format"] == "binary_little_endian" and not header["obj_info"]
    valid = depth > 0
    assert len(v) == valid.sum() == doc["ply"]["points"] == doc["ply"]["valid"]
    assert len(v) < depth.size
    # row-major order of the valid pixels: z is the depth, and each point projects onto its pixel
    vv, uu = np.nonzero(valid)
    pts = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    assert np.abs(pts[:, 2] - depth[valid] * 1e-4).max() < 1e-6
    assert np.abs(CAM.project(pts) - np.stack([uu, vv], axis=1)).max() < 2e-3
    # undistorted: the camera's Brown model matters here (a pinhole would be pixels off)
    pinhole = CameraModel(CAM.width, CAM.height, CAM.fx, CAM.fy, CAM.cx, CAM.cy)
    assert np.abs(pinhole.project(pts) - np.stack([uu, vv], axis=1)).max() > 0.5
    assert np.array_equal(v["intensity"], ir[valid].astype(np.float32))


def test_organized_and_ascii(synthetic):
    tmp, rec, depth, ir = synthetic
    out = tmp / "org.ply"
    assert main(["export", str(rec), "--frame", "0", "--ply", str(out), "--organized",
                 "--ascii"]) == 0
    header, v = read_ply_vertices(out)
    assert header["format"] == "ascii"
    assert header["obj_info"] == [f"width {CAM.width}", f"height {CAM.height}"]
    assert len(v) == depth.size
    z = v["z"].reshape(CAM.shape)
    assert np.array_equal(np.isnan(z), depth == 0)
    assert np.abs(z[depth > 0] - depth[depth > 0] * 1e-4).max() < 1e-6
    assert np.array_equal(v["intensity"].reshape(CAM.shape), ir.astype(np.float32))


def _write_json(path, data):
    path.write_text(json.dumps(data))
    return str(path)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_sphere_and_cuboid_meshes_lie_on_the_primitive(synthetic, suffix):
    tmp, rec, _, _ = synthetic
    init = _write_json(tmp / "sphere.json", SPHERE.to_json())
    out = tmp / f"sphere{suffix}"
    assert main(["export", str(rec), "--frame", "0", "--primitive-mesh", str(out), "--init",
                 init, "--primitive", "sphere", "--subdivisions", "2"]) == 0
    m = trimesh.load(out, process=False)
    assert len(m.vertices) == 162 and m.is_watertight
    r = np.linalg.norm(m.vertices - SPHERE.center_m, axis=1)
    assert np.abs(r - SPHERE.radius_m).max() < 1e-9
    box = Cuboid([0.0, 0.05, 1.0], [[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1]], [0.3, 0.2, 0.1])
    # the --json output of slcapture refine: the refined primitive is taken
    init = _write_json(tmp / "refined.json", {"primitive": "cuboid", "initial": box.to_json(),
                                              "refined": box.to_json()})
    out = tmp / f"box{suffix}"
    assert main(["export", str(rec), "--frame", "0", "--primitive-mesh", str(out), "--init",
                 init]) == 0
    m = trimesh.load(out, process=False)
    assert len(m.vertices) == 8 and len(m.faces) == 12 and m.is_watertight
    assert m.volume == pytest.approx(0.3 * 0.2 * 0.1, rel=1e-9)
    local = box.to_local(m.vertices)
    assert np.abs(np.abs(local) - box.half_extents).max() < 1e-9  # on the box's faces (corners)


def test_plane_patch_clipped_to_the_valid_depth_near_it(synthetic):
    tmp, rec, depth, _ = synthetic
    init = _write_json(tmp / "wall.json", {"detected": WALL.to_json()})
    out = tmp / "wall.ply"
    assert main(["export", str(rec), "--frame", "0", "--primitive-mesh", str(out), "--init",
                 init, "--step-px", "1"]) == 0
    m = trimesh.load(out, process=False)
    assert np.abs(m.vertices @ WALL.normal - WALL.distance_m).max() < 1e-9
    u, v = np.round(CAM.project(m.vertices)).astype(int).T
    assert (depth[v, u] > 0).all()                          # not in the hole
    on_wall = np.abs(depth[v, u] * 1e-4 - depth_from_primitives(CAM, [WALL])[v, u]) < 0.02
    assert on_wall.all()                                    # not on the sphere
    assert len(m.vertices) > 0.5 * (depth > 0).sum()
    # with a mask, the patch is the mask's
    mask = np.zeros(CAM.shape, np.uint8)
    mask[60:80, 5:40] = 255
    cv2.imwrite(str(tmp / "mask.png"), mask)
    assert main(["export", str(rec), "--frame", "0", "--primitive-mesh", str(tmp / "w2.obj"),
                 "--init", init, "--mask", str(tmp / "mask.png"), "--step-px", "1"]) == 0
    m = trimesh.load(tmp / "w2.obj", process=False)
    u, v = np.round(CAM.project(m.vertices)).astype(int).T
    assert len(m.vertices) == 20 * 35 and (mask[v, u] > 0).all()


def test_export_errors(synthetic, capsys):
    tmp, rec, _, _ = synthetic
    init = _write_json(tmp / "s.json", SPHERE.to_json())
    cases = [
        (["--frame", "0"], "nothing to write"),
        (["--frame", "5", "--ply", str(tmp / "x.ply")], "--frame 5 is out of range"),
        (["--frame", "1", "--ply", str(tmp / "x.ply")], "has no depth image"),
        (["--frame", "0", "--ply", str(tmp / "x.txt")], "ending in .ply"),
        (["--frame", "0", "--primitive-mesh", str(tmp / "x.stl"), "--init", init],
         "ending in .ply or .obj"),
        (["--frame", "0", "--primitive-mesh", str(tmp / "x.ply")], "give --init"),
        (["--frame", "0", "--ply", str(tmp / "x.ply"), "--init", init], "go with --primitive-mesh"),
        (["--frame", "0", "--primitive-mesh", str(tmp / "x.ply"), "--init", init,
          "--primitive", "plane"], "expected a plane but the JSON describes a sphere"),
        (["--frame", "0", "--primitive-mesh", str(tmp / "x.ply"), "--init",
          _write_json(tmp / "far.json", Plane([0, 0, 1], 9.0).to_json())],
         "no valid depth pixel lies within 0.02 m"),
    ]
    for extra, message in cases:
        assert main(["export", str(rec), *extra]) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith("slcapture export: error: ") and message in err, (extra, err)
    assert not (tmp / "x.ply").exists()


def test_refine_mesh_is_the_refined_plane(fixtures_dir, tmp_path, capsys):
    rec = fixtures_dir / "recordings" / "wall"
    cal = fixtures_dir / "recordings" / "true_calibration" / "calibration.json"
    out = tmp_path / "wall.ply"
    assert main(["refine", str(rec), "--frame", "0", "--calibration", str(cal), "--primitive",
                 "plane", "--json", "--no-progress", "--mesh", str(out)]) == 0
    refined = Plane(**json.loads(capsys.readouterr().out)["refined"])
    m = trimesh.load(out, process=False)
    assert np.abs(m.vertices @ refined.normal - refined.distance_m).max() < 1e-9
    camera = load_recording(rec).camera
    depth = load_recording(rec).load_depth(0)
    u, v = np.round(camera.project(m.vertices)).astype(int).T
    assert (depth[v, u] > 0).all() and len(m.vertices) > 0.5 * (depth > 0).sum() / 16
    assert main(["refine", str(rec), "--frame", "0", "--calibration", str(cal), "--primitive",
                 "plane", "--no-progress", "--mesh", str(tmp_path / "wall.stl")]) == 2
    assert "--mesh" in capsys.readouterr().err
