"""core.formats: dict ↔ dataclass round trips, unknown keys kept, errors name file and field."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from core.camera import CameraModel, Distortion
from core.formats import (
    CALIBRATION_FORMAT,
    DEFAULT_PATTERN_SCALE,
    RECORDING_FORMAT,
    FormatError,
    calibration_from_dict,
    calibration_pattern_name,
    calibration_pattern_scale,
    calibration_to_dict,
    camera_from_dict,
    jsonable,
    recording_from_dict,
    recording_to_dict,
)
from core.primitives import Plane
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform

SRC = "rec/recording.json"


def recording_dict() -> dict:
    return {
        "format": RECORDING_FORMAT,
        "device": {"vendor": "Orbbec", "model": "Astra", "serial": "X1"},
        "camera": {"width": 64, "height": 48, "fx": 57.0, "fy": 57.5, "cx": 31.5, "cy": 23.5,
                   "distortion": {"model": "brown", "coeffs": [0.1, -0.02, 0.001, 0.0, 0.003]}},
        "depth_unit_m": 0.001,
        "frames": [
            {"index": 0, "timestamp_s": 0.0, "ir": "frames/000000_ir.png",
             "depth": "frames/000000_depth.png", "emitter": True,
             "reference_plane": {"normal": [0, 0, 1], "distance_m": 1.0}},
            {"index": 1, "timestamp_s": 0.033, "ir": "frames/000001_ir.png", "emitter": False,
             "sim_truth": [{"name": "wall", "kind": "plane"}], "custom": {"a": 1}},
        ],
        "operator": "someone",
    }


def calibration(pattern_shape=(6, 8)) -> Calibration:
    cam = CameraModel(64, 48, 57.0, 57.0, 31.5, 23.5, Distortion("kannala_brandt", (0.1, 0, 0, 0)))
    proj = Projector(pattern_shape[1], pattern_shape[0], 40.0, 3.5, 2.5)
    t = RigidTransform.from_rotvec([0.01, -0.02, 0.003], [0.075, 0.001, -0.002])
    pattern = np.arange(np.prod(pattern_shape), dtype=np.float32).reshape(pattern_shape)
    return Calibration(cam, proj, t, pattern, quality={"cost": np.float64(0.25), "n": 3},
                       extra={"note": "kept"})


# -- camera ---------------------------------------------------------------------------------


def test_camera_round_trip_all_models():
    for dist in (Distortion(), Distortion("brown", (0.1, 0.01, 0.001, -0.002)),
                 Distortion("brown", (0.1, 0.01, 0.001, -0.002, 0.0004)),
                 Distortion("kannala_brandt", (0.01, 0.002, -0.001, 0.0003))):
        cam = CameraModel(640, 480, 570.1, 571.2, 319.4, 240.6, dist)
        back = camera_from_dict(json.loads(json.dumps(cam.to_dict())), "x")
        assert back == cam


def test_camera_without_distortion_is_pinhole():
    d = recording_dict()["camera"]
    del d["distortion"]
    assert camera_from_dict(d, SRC).distortion == Distortion()


@pytest.mark.parametrize(
    ("mutate", "field", "what"),
    [
        (lambda c: c.pop("fx"), "camera.fx", "missing"),
        (lambda c: c.update(width=0), "camera.width", "integer >= 1"),
        (lambda c: c.update(width=64.5), "camera.width", "integer"),
        (lambda c: c.update(height=True), "camera.height", "integer"),
        (lambda c: c.update(fy="570"), "camera.fy", "number"),
        (lambda c: c.update(fy=-1.0), "camera.fy", "positive"),
        (lambda c: c.update(cx=float("nan")), "camera.cx", "finite"),
        (lambda c: c.update(distortion=[]), "camera.distortion", "object"),
        (lambda c: c["distortion"].pop("model"), "camera.distortion.model", "missing"),
        (lambda c: c["distortion"].update(coeffs=3), "camera.distortion.coeffs", "list"),
        (lambda c: c["distortion"].update(coeffs=[1, "a", 2, 3]), "camera.distortion.coeffs[1]",
         "number"),
        (lambda c: c["distortion"].update(coeffs=[1, 2]), "camera.distortion", "coefficients"),
        (lambda c: c["distortion"].update(model="fisheye"), "camera.distortion", "not one of"),
    ],
)
def test_camera_errors_name_file_and_field(mutate, field, what):
    d = recording_dict()
    mutate(d["camera"])
    with pytest.raises(FormatError) as info:
        recording_from_dict(d, SRC)
    msg = str(info.value)
    assert msg.startswith(f"{SRC}: {field}: "), msg
    assert what in msg
    assert info.value.source == SRC and info.value.field == field


def test_camera_block_must_be_object():
    with pytest.raises(FormatError, match=r"x\.json: camera: expected an object, got a list"):
        camera_from_dict([1, 2], "x.json")


# -- recording ------------------------------------------------------------------------------


def test_recording_round_trip_preserves_unknown_keys():
    d = recording_dict()
    meta = recording_from_dict(copy.deepcopy(d), SRC)
    assert len(meta.frames) == 2
    f0, f1 = meta.frames
    assert isinstance(f0.reference_plane, Plane)
    assert f0.reference_plane.distance_m == 1.0
    assert f1.depth is None and f1.reference_plane is None and f1.emitter is False
    assert f1.extra == {"sim_truth": [{"name": "wall", "kind": "plane"}], "custom": {"a": 1}}
    assert meta.extra == {"operator": "someone"}
    assert meta.duration_s == pytest.approx(0.033)
    out = recording_to_dict(meta)
    # the rewrite is the input (planes come back with float normals)
    expected = copy.deepcopy(d)
    expected["frames"][0]["reference_plane"] = {"normal": [0.0, 0.0, 1.0], "distance_m": 1.0}
    assert json.loads(json.dumps(out)) == expected
    assert recording_to_dict(recording_from_dict(out, SRC)) == out


def test_recording_duration_of_one_frame_is_zero():
    d = recording_dict()
    d["frames"] = d["frames"][:1]
    assert recording_from_dict(d, SRC).duration_s == 0.0


def test_recording_other_version_says_what_is_supported():
    d = recording_dict()
    d["format"] = "slcapture.recording/2"
    with pytest.raises(FormatError, match=r"rec/recording\.json: format: unsupported format "
                       r"'slcapture\.recording/2'; this version reads 'slcapture\.recording/1'"):
        recording_from_dict(d, SRC)


@pytest.mark.parametrize(
    ("mutate", "field", "what"),
    [
        (lambda d: d.pop("format"), "format", "missing"),
        (lambda d: d.pop("device"), "device", "missing"),
        (lambda d: d.update(device="astra"), "device", "expected an object"),
        (lambda d: d.pop("camera"), "camera", "missing"),
        (lambda d: d.pop("depth_unit_m"), "depth_unit_m", "missing"),
        (lambda d: d.update(depth_unit_m=0), "depth_unit_m", "positive"),
        (lambda d: d.pop("frames"), "frames", "missing"),
        (lambda d: d.update(frames={}), "frames", "expected a list"),
        (lambda d: d["frames"].__setitem__(1, 5), "frames[1]", "expected an object"),
        (lambda d: d["frames"][1].pop("ir"), "frames[1].ir", "missing"),
        (lambda d: d["frames"][0].pop("index"), "frames[0].index", "missing"),
        (lambda d: d["frames"][0].update(index=-1), "frames[0].index", ">= 0"),
        (lambda d: d["frames"][1].update(index=0), "frames[1].index", "repeats"),
        (lambda d: d["frames"][0].pop("timestamp_s"), "frames[0].timestamp_s", "missing"),
        (lambda d: d["frames"][0].update(timestamp_s=None), "frames[0].timestamp_s", "number"),
        (lambda d: d["frames"][0].pop("emitter"), "frames[0].emitter", "missing"),
        (lambda d: d["frames"][0].update(emitter=1), "frames[0].emitter", "true or false"),
        (lambda d: d["frames"][0].update(ir=7), "frames[0].ir", "relative file path"),
        (lambda d: d["frames"][0].update(ir="/etc/passwd"), "frames[0].ir", "inside"),
        (lambda d: d["frames"][0].update(depth="../x.png"), "frames[0].depth", "inside"),
        (lambda d: d["frames"][0].update(reference_plane=[0, 0, 1]), "frames[0].reference_plane",
         "expected an object"),
        (lambda d: d["frames"][0].update(reference_plane={"normal": [0, 0, 1]}),
         "frames[0].reference_plane", "distance_m"),
        (lambda d: d["frames"][0].update(reference_plane={"center_m": [0, 0, 1], "radius_m": 1}),
         "frames[0].reference_plane", "expected a plane"),
    ],
)
def test_recording_errors_name_file_and_field(mutate, field, what):
    d = recording_dict()
    mutate(d)
    with pytest.raises(FormatError) as info:
        recording_from_dict(d, SRC)
    msg = str(info.value)
    assert msg.startswith(f"{SRC}: {field}: "), msg
    assert what in msg, msg


def test_recording_top_level_must_be_object():
    with pytest.raises(FormatError, match=r"^r\.json: expected an object, got a list"):
        recording_from_dict([], "r.json")


def test_frame_with_only_depth_is_valid():
    d = recording_dict()
    del d["frames"][0]["ir"]
    assert recording_from_dict(d, SRC).frames[0].ir is None


# -- calibration ----------------------------------------------------------------------------


def test_calibration_round_trip():
    cal = calibration()
    d = json.loads(json.dumps(calibration_to_dict(cal, pattern_scale=0.5)))
    assert d["format"] == CALIBRATION_FORMAT
    assert d["pattern"] == "pattern.png"
    assert d["quality"] == {"cost": 0.25, "n": 3}
    assert d["note"] == "kept"
    assert set(d["camera_to_projector"]) == {"rotation", "translation_m"}
    assert calibration_pattern_name(d, "c.json") == "pattern.png"
    assert calibration_pattern_scale(d, "c.json") == 0.5
    back = calibration_from_dict(d, cal.pattern, "c.json")
    assert back.camera == cal.camera and back.projector == cal.projector
    np.testing.assert_allclose(back.camera_to_projector.rotation, cal.camera_to_projector.rotation,
                               atol=1e-15)
    np.testing.assert_array_equal(back.camera_to_projector.translation_m,
                                  cal.camera_to_projector.translation_m)
    np.testing.assert_array_equal(back.pattern, cal.pattern)
    assert back.quality == {"cost": 0.25, "n": 3}
    assert back.extra == {"note": "kept"}  # pattern_scale is consumed, not carried as extra


def test_calibration_camera_psf_round_trip_and_old_files():
    from dataclasses import replace

    cal = calibration()
    d = calibration_to_dict(cal)
    assert "camera_psf" not in d  # 0: not modelled, written as before
    assert calibration_from_dict(d, cal.pattern, "c.json").psf_sigma_px == 0.0
    d = json.loads(json.dumps(calibration_to_dict(replace(cal, psf_sigma_px=0.62))))
    assert d["camera_psf"] == {"model": "gaussian", "sigma_px": 0.62}
    back = calibration_from_dict(d, cal.pattern, "c.json")
    assert back.psf_sigma_px == 0.62 and "camera_psf" not in back.extra


def test_calibration_default_scale():
    d = calibration_to_dict(calibration())
    assert "pattern_scale" not in d
    assert calibration_pattern_scale(d) == DEFAULT_PATTERN_SCALE


@pytest.mark.parametrize(
    ("mutate", "field", "what"),
    [
        (lambda d: d.update(format="slcapture.recording/1"), "format", "unsupported"),
        (lambda d: d.pop("projector"), "projector", "missing"),
        (lambda d: d["projector"].pop("f"), "projector.f", "missing"),
        (lambda d: d["projector"].update(f=0), "projector.f", "positive"),
        (lambda d: d["projector"].update(width=2.5), "projector.width", "integer"),
        (lambda d: d.pop("camera_to_projector"), "camera_to_projector", "missing"),
        (lambda d: d["camera_to_projector"].update(rotation=[[1, 0], [0, 1]]),
         "camera_to_projector.rotation", "shape [3, 3]"),
        (lambda d: d["camera_to_projector"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, "x"]]),
         "camera_to_projector.rotation", "numbers of shape"),
        (lambda d: d["camera_to_projector"].update(rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
         "camera_to_projector.rotation", "orthonormal"),
        (lambda d: d["camera_to_projector"].update(translation_m=[0, float("inf"), 0]),
         "camera_to_projector.translation_m", "finite"),
        (lambda d: d.pop("pattern"), "pattern", "missing"),
        (lambda d: d.update(pattern="../p.png"), "pattern", "inside"),
        (lambda d: d.update(pattern_scale=-1), "pattern_scale", "positive"),
        (lambda d: d.update(quality=[1]), "quality", "expected an object"),
        (lambda d: d.pop("camera"), "camera", "missing"),
        (lambda d: d.update(camera_psf={"model": "disc", "sigma_px": 1}), "camera_psf.model",
         "gaussian"),
        (lambda d: d.update(camera_psf={"model": "gaussian"}), "camera_psf.sigma_px", "missing"),
        (lambda d: d.update(camera_psf={"model": "gaussian", "sigma_px": 11}),
         "camera_psf.sigma_px", "0 to 10"),
        (lambda d: d.update(camera_psf=[0.6]), "camera_psf", "expected an object"),
    ],
)
def test_calibration_errors_name_file_and_field(mutate, field, what):
    cal = calibration()
    d = json.loads(json.dumps(calibration_to_dict(cal)))
    mutate(d)
    with pytest.raises(FormatError) as info:
        calibration_from_dict(d, cal.pattern, "cal/calibration.json")
    msg = str(info.value)
    assert msg.startswith(f"cal/calibration.json: {field}: "), msg
    assert what in msg, msg


def test_calibration_pattern_of_wrong_size():
    cal = calibration()
    d = calibration_to_dict(cal)
    with pytest.raises(FormatError, match=r"c\.json: pattern: the pattern image is 9x6 but the "
                       r"projector is 8x6"):
        calibration_from_dict(d, np.zeros((6, 9), np.float32), "c.json")


def test_calibration_to_dict_refuses_bad_pattern_name():
    with pytest.raises(FormatError, match="pattern"):
        calibration_to_dict(calibration(), pattern_name="/abs/pattern.png")


def test_jsonable_converts_numpy():
    out = jsonable({"a": np.arange(3), "b": (np.float32(1.5), np.bool_(True)), 3: np.int64(4)})
    assert out == {"a": [0, 1, 2], "b": [1.5, True], "3": 4}
    json.dumps(out)


def test_extra_keys_never_stand_in_for_known_ones():
    d = recording_dict()
    meta = recording_from_dict(d, SRC)
    import dataclasses

    f1 = dataclasses.replace(meta.frames[1], extra={"depth": "evil.png", "kept": 1})
    meta = dataclasses.replace(meta, frames=(meta.frames[0], f1),
                               extra={"frames": [], "note": "n"})
    out = recording_to_dict(meta)
    assert "depth" not in out["frames"][1] and out["frames"][1]["kept"] == 1
    assert len(out["frames"]) == 2 and out["note"] == "n"
    cal = calibration()
    cal = Calibration(cal.camera, cal.projector, cal.camera_to_projector, cal.pattern,
                      extra={"pattern": "other.png", "x": 2})
    c = calibration_to_dict(cal)
    assert c["pattern"] == "pattern.png" and c["x"] == 2
