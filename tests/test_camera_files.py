"""OpenCV FileStorage and ROS camera_info files: written files read back with cv2.FileStorage
and PyYAML directly, hand-written files in tests/data read by ``load_camera_file``, the
``calibration export`` command, and ``--camera`` of other commands taking these files."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from core.camera import CameraModel, Distortion
from core.formats import FormatError
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform, rotvec_to_matrix
from drivers.camera_files import (
    load_camera_file,
    read_opencv_file,
    read_ros_file,
    ros_projector_path,
    write_opencv,
    write_ros,
)
from drivers.storage import save_calibration
from slcapture.cli import main

DATA = Path(__file__).parent / "data"
HAND_CAMERA = CameraModel(640, 480, 570.25, 571.5, 319.75, 240.125,
                          Distortion("brown", (0.125, -0.25, 0.001, -0.002, 0.0625)))
HAND_PROJECTOR = Projector(639, 480, 580.0, 320.0, 240.0)
HAND_POSE = RigidTransform(np.eye(3), [-0.075, 0.0, 0.0])

CAMERAS = {
    "brown": HAND_CAMERA,
    "brown4": CameraModel(640, 480, 565.0, 566.0, 320.5, 239.5,
                          Distortion("brown", (0.1, -0.2, 0.001, 0.002))),
    "kannala_brandt": CameraModel(640, 480, 400.0, 401.0, 321.0, 238.0,
                                  Distortion("kannala_brandt", (0.01, -0.02, 0.003, -0.0004))),
    "none": CameraModel(640, 480, 569.36, 569.23, 318.83, 241.25),
}


def _calibration(camera: CameraModel) -> Calibration:
    pose = RigidTransform(rotvec_to_matrix([0.001, -0.002, 0.0005]), [-0.0749, 0.0003, -0.0002])
    dots = (np.random.default_rng(1).random((472, 602)) < 0.1).astype(np.float32) + 0.05
    return Calibration(camera, Projector(602, 472, 533.37, 300.5, 236.0), pose, dots)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_opencv_file_read_by_cv2_filestorage(tmp_path, name):
    cal = _calibration(CAMERAS[name])
    path = write_opencv(tmp_path / "cal.yaml", cal)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert int(fs.getNode("image_width").real()) == 640
    assert int(fs.getNode("image_height").real()) == 480
    assert np.array_equal(fs.getNode("camera_matrix").mat(), cal.camera.K)
    model = fs.getNode("distortion_model").string()
    d = fs.getNode("distortion_coefficients").mat().reshape(-1)
    if name == "kannala_brandt":
        assert model == "equidistant" and np.array_equal(d, cal.camera.distortion.coeffs)
    else:
        assert model == "plumb_bob" and d.shape == (5,)
        assert np.array_equal(d, cal.camera.distortion.opencv_coeffs() if name != "none"
                              else np.zeros(5))
    kp = fs.getNode("projector_matrix").mat()
    assert np.array_equal(kp, [[533.37, 0, 300.5], [0, 533.37, 236.0], [0, 0, 1]])
    assert int(fs.getNode("projector_width").real()) == 602
    r, t = fs.getNode("R").mat(), fs.getNode("T").mat()
    assert np.array_equal(r, cal.camera_to_projector.rotation)
    assert np.array_equal(t.reshape(-1), cal.camera_to_projector.translation_m)
    # x_p = R x_c + T: the projector centre is -R^T T in the camera frame
    assert fs.getNode("baseline_m").real() == pytest.approx(np.linalg.norm(r.T @ t), abs=1e-15)
    fs.release()
    # and back: the same camera (Brown with 4 coefficients comes back with k3 = 0)
    camera, projector, pose = read_opencv_file(path)
    expected = CAMERAS[name]
    if name == "brown4":
        expected = CameraModel(640, 480, 565.0, 566.0, 320.5, 239.5,
                               Distortion("brown", (0.1, -0.2, 0.001, 0.002, 0.0)))
    assert camera == expected == load_camera_file(path)
    assert projector == cal.projector
    assert np.array_equal(pose.rotation, cal.camera_to_projector.rotation)
    assert np.array_equal(pose.translation_m, cal.camera_to_projector.translation_m)


def test_opencv_file_of_opencvs_calibration_sample():
    # OpenCV's calibration sample: %YAML:1.0, a 5x1 distortion column, no distortion_model
    assert load_camera_file(DATA / "opencv_sample.yaml") == HAND_CAMERA
    _, projector, pose = read_opencv_file(DATA / "opencv_sample.yaml")
    assert projector is None and pose is None


def test_ros_files_match_the_hand_checked_ones(tmp_path):
    cal = Calibration(HAND_CAMERA, HAND_PROJECTOR, HAND_POSE, np.ones((480, 639), np.float32))
    written = write_ros(tmp_path / "ir.yaml", cal)
    assert written == [tmp_path / "ir.yaml", tmp_path / "ir_projector.yaml"]
    assert ros_projector_path(tmp_path / "ir.yaml") == written[1]
    for ours, hand in zip(written, ("ros_ir.yaml", "ros_ir_projector.yaml"), strict=True):
        got = yaml.safe_load(ours.read_text())
        want = yaml.safe_load((DATA / hand).read_text())
        assert got.keys() == want.keys()
        for key, value in want.items():
            if isinstance(value, dict):
                assert got[key]["rows"] == value["rows"] and got[key]["cols"] == value["cols"]
                assert np.array_equal(got[key]["data"], value["data"]), (hand, key)
            else:
                assert got[key] == value, (hand, key)
    assert load_camera_file(DATA / "ros_ir.yaml") == HAND_CAMERA
    projector, pose = read_ros_file(DATA / "ros_ir_projector.yaml", projector=True)
    assert projector == HAND_PROJECTOR
    assert np.array_equal(pose.rotation, np.eye(3))
    assert np.array_equal(pose.translation_m, [-0.075, 0, 0])


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_ros_round_trip(tmp_path, name):
    cal = _calibration(CAMERAS[name])
    cam_path, proj_path = write_ros(tmp_path / "c.yaml", cal, camera_name="astra_ir")
    info = yaml.safe_load(cam_path.read_text())
    assert info["camera_name"] == "astra_ir"
    assert info["distortion_model"] == ("equidistant" if name == "kannala_brandt"
                                        else "plumb_bob")
    assert len(info["distortion_coefficients"]["data"]) == (4 if name == "kannala_brandt"
                                                            else 5)
    back = load_camera_file(cam_path)
    if name == "brown4":
        assert back.distortion.coeffs == (*CAMERAS[name].distortion.coeffs, 0.0)
    else:
        assert back == CAMERAS[name]
    projector, pose = read_ros_file(proj_path, projector=True)
    assert projector == cal.projector
    assert np.abs(pose.rotation - cal.camera_to_projector.rotation).max() < 1e-12
    assert np.abs(pose.translation_m - cal.camera_to_projector.translation_m).max() < 1e-12


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_camera_file_errors_name_the_file_and_field(tmp_path):
    ros = (DATA / "ros_ir.yaml").read_text()
    cases = [
        (ros.replace("plumb_bob", "rational_polynomial"), "unsupported distortion model"),
        (ros.replace("distortion_model: plumb_bob", "distortion_model: equidistant"),
         "equidistant takes 4 coefficients"),
        (ros.replace("  data: [570.25, 0, 319.75, 0, 571.5, 240.125, 0, 0, 1]",
                     "  data: [570.25, 0, 319.75]"), "camera_matrix.data: expected 9 numbers"),
        (ros.replace("image_width: 640\n", ""), "image_width: missing"),
        (ros.replace("data: [570.25, 0, 319.75, 0, 571.5", "data: [570.25, 2, 319.75, 0, 571.5"),
         "no skew"),
        (ros.replace("distortion_model: plumb_bob", "distortion_model: none"),
         "model 'none' takes no coefficients"),
        (ros.replace("data: [0.125, -0.25, 0.001, -0.002, 0.0625]", "data: [0.125, -0.25, 0.0]")
         .replace("cols: 5", "cols: 3"), "plumb_bob takes 5 coefficients"),
        (ros.replace("  rows: 3\n  cols: 3\n  data: [570.25",
                     "  rows: 2\n  cols: 3\n  data: [570.25"),
         "camera_matrix: expected rows 3, cols 3"),
        ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: 5\n",
         "camera_matrix: expected an opencv-matrix"),
        ((DATA / "opencv_sample.yaml").read_text().replace("flags: 0", "distortion_model: 5"),
         "distortion_model: expected a string"),
        ("%YAML:1.0\n---\n- 1\n- 2\n", "not an OpenCV camera file"),
        ("just: [text\n", "not valid YAML"),
        ("hello: 1\n", "not a camera file"),
        ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n", "camera_matrix: missing"),
        ("%YAML:1.0\n---\nimage_width: 6.5\n", "image_width: expected an integer"),
        (json.dumps({"format": "other"}), "slcapture.camera/1"),
        ("{not json", "not valid JSON"),
    ]
    for i, (text, message) in enumerate(cases):
        path = _write(tmp_path, f"c{i}.yaml", text)
        with pytest.raises(FormatError, match=message) as info:
            load_camera_file(path)
        assert str(path) in str(info.value)
    with pytest.raises(FormatError, match="missing"):
        load_camera_file(tmp_path / "nothing.yaml")
    bad = _write(tmp_path, "p.yaml", (DATA / "ros_ir_projector.yaml").read_text()
                 .replace("[580, 0, 320, 0, 580,", "[580, 0, 320, 0, 590,"))
    with pytest.raises(FormatError, match="one focal length"):
        read_ros_file(bad, projector=True)


@pytest.fixture
def saved_calibration(tmp_path):
    return save_calibration(_calibration(CAMERAS["brown"]), tmp_path / "cal")


def test_calibration_export_command(saved_calibration, tmp_path, capsys):
    out = tmp_path / "cv" / "cal.yaml"
    assert main(["calibration", "export", str(saved_calibration), "--format", "opencv",
                 str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"format": "opencv", "files": [str(out)]}
    assert load_camera_file(out) == CAMERAS["brown"]
    out = tmp_path / "ros" / "astra.yml"
    assert main(["calibration", "export", str(saved_calibration.parent), "--format", "ros",
                 str(out), "--camera-name", "astra"]) == 0
    assert capsys.readouterr().out.split() == [str(out), str(tmp_path / "ros" /
                                                             "astra_projector.yml")]
    assert yaml.safe_load(out.read_text())["camera_name"] == "astra"
    assert load_camera_file(out) == CAMERAS["brown"]
    assert main(["calibration", "export", str(saved_calibration), "--format", "opencv",
                 str(tmp_path / "x.txt")]) == 2
    assert "x.txt: expected a file name ending in .yaml or .yml" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["calibration", "export", str(saved_calibration), "--format", "xml",
              str(tmp_path / "x.yaml")])
    assert "invalid choice: 'xml'" in capsys.readouterr().err
    assert main(["calibration", "export", str(tmp_path / "none.json"), "--format", "ros",
                 str(tmp_path / "x.yaml")]) == 2
    assert "none.json: missing" in capsys.readouterr().err
    assert not (tmp_path / "x.yaml").exists()


def test_calibrate_camera_option_reads_opencv_and_ros(fixtures_dir, tmp_path, capsys):
    """``slcapture calibrate --camera`` parses both: a camera of the wrong size is refused
    with the size it read from the file."""
    small = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
    rec = fixtures_dir / "recordings" / "calibration"
    for path in (write_opencv(tmp_path / "cv.yaml", small),
                 write_ros(tmp_path / "ros.yaml", small)[0]):
        assert main(["calibrate", str(rec), "--out", str(tmp_path / "x"), "--camera",
                     str(path), "--no-progress"]) == 2
        assert "--camera is 64x48" in capsys.readouterr().err
    garbage = _write(tmp_path, "g.yaml", "hello: 1\n")
    assert main(["calibrate", str(rec), "--out", str(tmp_path / "x"), "--camera",
                 str(garbage), "--no-progress"]) == 2
    assert "not a camera file" in capsys.readouterr().err


@pytest.mark.parametrize("ext", ["xml", "json"])
def test_opencv_xml_and_json_and_slcapture_calibration(tmp_path, ext, saved_calibration):
    cam = CAMERAS["kannala_brandt"]
    path = str(tmp_path / f"c.{ext}")
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cam.width)
    fs.write("image_height", cam.height)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_model", "equidistant")
    fs.write("distortion_coefficients", np.array([cam.distortion.coeffs]))
    fs.release()
    assert load_camera_file(path) == cam
    # a calibration.json's camera block
    assert load_camera_file(saved_calibration) == CAMERAS["brown"]
