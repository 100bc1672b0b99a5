"""Box detection at a dimensioning station (issue 11, item 6), on simulated frames.

The camera looks down (floor normal ``[0, sin a, cos a]``, a = 0–12°) at a floor 1.2–2.2 m
below; boxes rest on it. Scenes are built here (``station``) and rendered once per module
by ``drivers.sim`` (VGA, about 1–2 s a frame); the truth comes from the simulator.

Tolerances: the sum of the three dimension errors within 2.5 cm for parcels (10 × 10 × 5 and
12 × 10 × 6 cm, whose edges the depth's 9 px matching window blurs by 1–1.5 cm each at
2 m), 1.6 cm for the 32.4 × 26.4 × 10 cm box (a fresh unit in ``test_detect_sim``).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from core.detect import BoxRefused, detect_box
from core.metrics import cuboid_errors
from core.primitives import primitive_from_json
from drivers.sim import Simulator, parse_scene
from drivers.storage import load_recording
from slcapture.cli import main


def station(tilt_deg, floor_m, boxes, unit=7):
    """A scene: a floor ``floor_m`` below a camera tilted by ``tilt_deg`` from looking straight
    down, and boxes ``(size_m, yaw_deg, (offset along the floor's two axes, m))`` — the
    scenes of ``benchmarks/detect.py --stations``."""
    from benchmarks.detect import station_scene

    return station_scene(unit, tilt_deg, floor_m, boxes)


SCENES = {
    "parcel_2m": station(0.0, 2.0, [((0.10, 0.10, 0.05), 30.0, (0.0, 0.0))]),
    "parcel_2m_square": station(0.0, 2.0, [((0.10, 0.10, 0.05), 0.0, (0.05, -0.03))]),
    "parcel_1.2m": station(5.0, 1.2, [((0.12, 0.10, 0.06), 20.0, (0.0, 0.0))]),
    "parcel_1.9m": station(3.0, 1.9, [((0.12, 0.10, 0.06), 35.0, (0.0, 0.0))]),
    "box_1.5m": station(5.0, 1.5, [((0.324, 0.264, 0.10), 20.0, (0.0, 0.0))]),
    "cut_by_border": station(5.0, 1.4, [((0.4, 0.3, 0.15), 10.0, (0.0, 0.7))]),
    "touching_one_height": station(5.0, 1.6, [((0.3, 0.2, 0.15), 0.0, (0.0, -0.1)),
                                              ((0.3, 0.2, 0.15), 0.0, (0.1, 0.1))]),
    "touching_two_heights": station(5.0, 1.6, [((0.3, 0.2, 0.15), 0.0, (0.0, -0.1)),
                                               ((0.3, 0.2, 0.10), 0.0, (0.0, 0.1))]),
}


@pytest.fixture(scope="module")
def frames():
    """Rendered frames by scene name: ``(frame, simulator, truths)`` (rendered on demand)."""
    cache = {}

    def get(name):
        if name not in cache:
            sim = Simulator(parse_scene(SCENES[name], name))
            frame = sim.render(0)
            truths = [primitive_from_json(t["primitive"]) for t in frame.extra["sim_truth"]
                      if t["kind"] == "cuboid"]
            cache[name] = (frame, sim, truths)
        return cache[name]

    return get


@pytest.mark.parametrize("name, tol_m", [("parcel_2m", 0.025), ("parcel_2m_square", 0.025),
                                         ("parcel_1.2m", 0.025), ("parcel_1.9m", 0.025),
                                         ("box_1.5m", 0.016)])
def test_station_boxes_are_found_small_parcels_included(frames, name, tol_m):
    frame, _, (truth,) = frames(name)
    det = detect_box(frame.depth_m(), frame.camera)
    err = cuboid_errors(det.primitive, truth)
    assert err.dimension_m < tol_m, f"{name}: dimension error {err.dimension_m * 1000:.1f} mm"
    assert err.center_m < 0.03, f"{name}: centre error {err.center_m * 1000:.1f} mm"
    assert abs(det.primitive.size_m[2] - truth.size_m[2]) < 0.01


def test_parcel_top_is_too_small_for_the_cell_segmentation_alone(frames):
    """Why parcels were missed: the 10 cm top at 2 m is 28 px, 3.5 cells of 8 px; every cell's
    3 x 3 neighbourhood holds the floor, so no segment grows there. The height map over the
    floor finds it; with no floor outside the box, there is no height map and no top."""
    from core.pointcloud import points_from_depth
    from core.segment import segment_planes

    frame, sim, _ = frames("parcel_2m")
    box = sim.object_mask(0, "box0")
    points, valid = points_from_depth(frame.depth_m(), frame.camera)
    seg = segment_planes(points, valid)
    on_box = seg.labels[box]
    assert np.count_nonzero(on_box >= 0) < 0.1 * box.sum()  # the top is no segment
    det = detect_box(frame.depth_m(), frame.camera)
    assert np.count_nonzero(det.mask & box) > 0.5 * box.sum()


def _silhouette_png(sim, name, path):
    """The box's TRUE silhouette (the simulator's pixels wholly on it) as an 8-bit PNG."""
    m = sim.object_mask(0, name)
    assert cv2.imwrite(str(path), np.where(m, 255, 0).astype(np.uint8))
    return m


def test_mask_marks_the_box_and_the_floor_is_found_outside_it(frames, tmp_path):
    frame, sim, (truth,) = frames("box_1.5m")
    mask = _silhouette_png(sim, "box0", tmp_path / "box.png")
    free = detect_box(frame.depth_m(), frame.camera)
    masked = detect_box(frame.depth_m(), frame.camera, mask)
    e_free = cuboid_errors(free.primitive, truth).dimension_m
    e_mask = cuboid_errors(masked.primitive, truth).dimension_m
    assert e_mask < 0.016 and abs(e_mask - e_free) < 0.003
    # the floor came from outside the mask: the detected floor is the true floor
    floor = masked.extra["floor_plane"]
    true_floor = next(primitive_from_json(t["primitive"]) for t in frame.extra["sim_truth"]
                      if t["kind"] == "plane")
    assert abs(floor.distance_m - true_floor.distance_m) < 0.03
    assert masked.extra["floor_support"] > 10 * mask.sum()  # the floor around the box


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """``recorded(name)``: ``slcapture simulate`` of a scene (one frame) with the unit's
    calibration exported; ``(recording dir, calibration.json)``, made once per module."""
    cache = {}

    def get(name):
        if name not in cache:
            d = tmp_path_factory.mktemp(name)
            scene = d / "scene.json"
            scene.write_text(json.dumps(SCENES[name]))
            rec, cal = d / "rec", d / "cal"
            assert main(["simulate", str(scene), "--out", str(rec), "--frames", "1",
                         "--export-calibration", str(cal)]) == 0
            cache[name] = (rec, cal / "calibration.json")
        return cache[name]

    return get


def test_cli_refine_with_the_box_mask_and_no_init(frames, recorded, tmp_path, capsys):
    """``slcapture refine --primitive cuboid --mask BOX.png`` without ``--init``: detected inside
    the mask, with the floor outside it, then refined (it used to fail: no box top found)."""
    _, sim, (truth,) = frames("box_1.5m")
    rec, cal = recorded("box_1.5m")
    mask = tmp_path / "box.png"
    _silhouette_png(sim, "box0", mask)
    capsys.readouterr()
    assert main(["refine", str(rec), "--frame", "0", "--calibration", str(cal),
                 "--primitive", "cuboid", "--mask", str(mask), "--json", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    initial = primitive_from_json(out["initial"], "cuboid")
    assert cuboid_errors(initial, truth).dimension_m < 0.016
    frame = load_recording(rec).load_frame(0)
    free = detect_box(frame.depth_m(), frame.camera)
    assert abs(cuboid_errors(free.primitive, truth).dimension_m
               - cuboid_errors(initial, truth).dimension_m) < 0.003


@pytest.mark.parametrize("name, reason, message", [
    ("cut_by_border", "box_touches_border", "reaches the edge of the image"),
    ("touching_one_height", "several_boxes", "not one rectangle"),
    ("touching_two_heights", "several_boxes", "boxes touching each other"),
])
def test_boxes_cut_by_the_border_or_touching_are_refused(frames, name, reason, message):
    frame, _, _ = frames(name)
    with pytest.raises(BoxRefused, match=message) as info:
        detect_box(frame.depth_m(), frame.camera)
    assert info.value.reason == reason
    assert info.value.detection is not None and info.value.detection.kind == "cuboid"


def test_a_mask_on_one_of_two_touching_boxes_does_not_hide_the_other(frames):
    frame, sim, _ = frames("touching_two_heights")
    for name in ("box0", "box1"):
        with pytest.raises(BoxRefused, match="boxes touching each other") as info:
            detect_box(frame.depth_m(), frame.camera, sim.object_mask(0, name))
        assert info.value.reason == "several_boxes"


def test_the_rules_keep_single_boxes(frames):
    """The refusal figures of single boxes stay clear of their limits."""
    for name in ("parcel_2m", "parcel_1.9m", "box_1.5m"):
        frame, _, _ = frames(name)
        det = detect_box(frame.depth_m(), frame.camera)
        assert det.extra["top_outline_band_px"] < 4.5, name
    frame, _, _ = frames("touching_one_height")
    with pytest.raises(BoxRefused) as info:
        detect_box(frame.depth_m(), frame.camera)
    assert info.value.detection.extra["top_outline_band_px"] > 10.5


def test_a_refused_box_exits_3_with_the_reason(recorded, capsys):
    rec, cal = recorded("touching_two_heights")
    capsys.readouterr()
    assert main(["detect", str(rec), "--primitive", "cuboid"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("slcapture detect: error: box refused (several_boxes):")
    assert main(["detect", str(rec), "--primitive", "cuboid", "--json"]) == 3
    out = json.loads(capsys.readouterr().out)
    assert out["refused"]["code"] == "several_boxes" and out["frame"] == 0
    assert main(["refine", str(rec), "--frame", "0", "--calibration", str(cal),
                 "--primitive", "cuboid", "--no-progress"]) == 3
    assert "box refused (several_boxes)" in capsys.readouterr().err


def test_the_service_answers_422_with_the_reason_and_uses_the_mask(frames, recorded):
    """``POST /v1/dimensioning`` and ``/v1/refinements``: a refused box is a 422 with its code
    and stores nothing; a cuboid refinement with the box's mask and no init is detected with
    the floor outside the mask."""
    import base64
    import tempfile

    from fastapi.testclient import TestClient
    from test_service_helpers import zip_dir

    from slcapture.service import Settings, create_app
    from slcapture.service.devices import DeviceManager

    def upload(c, name):
        rec, cal = recorded(name)
        r = c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(rec))})
        k = c.post("/v1/calibrations", files={"file": ("c.zip", zip_dir(cal.parent))})
        assert r.status_code == 201 and k.status_code == 201, (r.text, k.text)
        return r.json()["id"], k.json()["id"]

    with tempfile.TemporaryDirectory() as data, TestClient(create_app(
            Settings(data_dir=data, open_devices=False), devices=DeviceManager([]))) as c:
        rec_id, cal_id = upload(c, "touching_two_heights")
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id}
        r = c.post("/v1/dimensioning", json=body)
        assert r.status_code == 422 and r.json()["error"]["code"] == "several_boxes", r.text
        r = c.post("/v1/refinements", json={**body, "primitive": "cuboid"})
        assert r.status_code == 422 and r.json()["error"]["code"] == "several_boxes", r.text
        assert c.get("/v1/measurements").json()["items"] == []
        rec_id, cal_id = upload(c, "box_1.5m")
        _, sim, (truth,) = frames("box_1.5m")
        ok, png = cv2.imencode(".png", np.where(sim.object_mask(0, "box0"), 255, 0)
                               .astype(np.uint8))
        assert ok
        r = c.post("/v1/refinements", json={
            "recording_id": rec_id, "frame": 0, "calibration_id": cal_id,
            "primitive": "cuboid", "mask_png_base64": base64.b64encode(png.tobytes()).decode()})
        assert r.status_code == 200, r.text
        initial = primitive_from_json(r.json()["initial"], "cuboid")
        assert cuboid_errors(initial, truth).dimension_m < 0.016


def test_a_raised_top_of_collinear_pixels_is_no_top():
    # the robustness sweep's box seen through the Kinect pattern: a raised-region candidate
    # whose inliers lie on one line made Plane.fit raise ValueError out of detect_box
    from benchmarks.measure import depth_m
    from benchmarks.robustness import BOX_POSES, ROWS, box_doc

    sim = Simulator(parse_scene(box_doc(ROWS["Kinect pattern"], BOX_POSES[0]), "k"), seed=0)
    truth = next(t for t in sim.truth(0) if t["kind"] == "cuboid")["primitive"]
    det = detect_box(depth_m(sim.render(0)), sim.true_calibration().camera)
    assert np.max(np.abs(np.sort(det.primitive.size_m) - np.sort(truth.size_m))) < 0.01


@pytest.mark.parametrize("kind, n, k", [("overhead", 24, 8), ("overhead", 24, 11),
                                        ("oblique", 8, 4)])
def test_realistic_station_boxes_are_measured_not_refused(kind, n, k):
    """Boxes of ``benchmarks/stations.py`` (realistic profile) that were refused as
    ``several_boxes``: a 68 × 27 × 16 cm box 0.9 m below the camera whose top the cell
    segmentation left half out (speckled depth in 2.5 mm steps: its outline notched), a
    60 × 34 × 22 cm one (a quarter left out) and a 10 × 10 × 16 cm parcel seen at 45°, where
    a level band across its side face was taken for its top and the real top for another
    box. Each is one whole box: measured, its height within 5 mm."""
    from benchmarks.stations import generate_stations, station_doc

    st = generate_stations(n, kind, 0)[k]
    frame = Simulator(parse_scene(station_doc(st, realistic=True), "station")).render(0)
    det = detect_box(frame.depth_m(), frame.camera)
    err = cuboid_errors(det.primitive, st.box)
    assert max(err.dims_m[:2]) < 0.015 and err.dims_m[2] < 0.005
