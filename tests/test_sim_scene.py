"""Scene files: every fixture loads; bad files fail with the file and field named."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from drivers.sim import SceneError, load_scene, parse_scene
from drivers.sim.presets import PRESETS, sample_unit

GOOD = {
    "format": "slcapture.scene/1",
    "sensor": "astra",
    "unit": {"seed": 1},
    "objects": [
        {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 1.5},
        {"name": "board", "type": "board", "center_m": [0, 0, 1], "size_m": [0.4, 0.3],
         "material": {"albedo": 0.8, "texture": {"type": "checker", "square_m": 0.04,
                                                 "squares": [7, 5]}}},
        {"name": "ball", "type": "sphere", "center_m": [0, 0, 1], "radius_m": 0.1,
         "material": {"texture": {"type": "noise", "scale_m": 0.02, "seed": 3}}},
        {"name": "box", "type": "box", "center_m": [0, 0, 1], "rotvec_deg": [0, 0, 30],
         "size_m": [0.3, 0.2, 0.1]},
    ],
    "shots": [{"object": "board", "center_m": [0, 0, 0.8], "rotvec_deg": [5, 0, 0]},
              {"object": "wall", "normal": [0, 0.1, 1], "distance_m": 1.2}],
}


def test_all_fixture_scenes_load(fixtures_dir):
    paths = sorted((fixtures_dir / "scenes").glob("*.json"))
    names = [p.stem for p in paths]
    # the list: a white wall, a textured board, a sphere, a box, a calibration sequence
    assert any("wall" in n for n in names)
    for needed in ("textured_board", "sphere_on_wall", "box_on_floor", "calibration_sequence"):
        assert needed in names
    for p in paths:
        scene = load_scene(p)
        assert scene.objects and scene.sensor in PRESETS
    assert len(load_scene(fixtures_dir / "scenes" / "calibration_sequence.json").shots) >= 5


def test_good_scene_parses_and_shots_move_objects():
    scene = parse_scene(GOOD, "good.json")
    assert [o.type for o in scene.objects] == ["plane", "board", "sphere", "box"]
    moved = scene.objects_for_shot(0)
    np.testing.assert_allclose(moved[1].geometry["center_m"], [0, 0, 0.8])
    assert moved[0].geometry["distance_m"] == 1.5
    wall = scene.objects_for_shot(1)[0]
    assert wall.geometry["distance_m"] == 1.2
    np.testing.assert_allclose(np.linalg.norm(wall.geometry["normal"]), 1.0)
    # rotvec_deg [0, 0, 30]: the box's x axis is rotated by 30 degrees about z
    r = scene.objects[3].geometry["rotation"]
    np.testing.assert_allclose(r[:, 0], [np.cos(np.pi / 6), np.sin(np.pi / 6), 0], atol=1e-12)


def _bad(path: list, value, delete: bool = False) -> dict:
    doc = copy.deepcopy(GOOD)
    node = doc
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


# (document, words the message must contain)
BAD_CASES = [
    (_bad(["format"], "slcapture.scene/9"), "format"),
    (_bad(["sensor"], "realsense"), "sensor"),
    (_bad(["unit"], []), "unit"),
    (_bad(["unit", "seed"], -1), "unit.seed"),
    (_bad(["unit", "flux"], 1), "unit.flux"),
    (_bad(["unit", "fx"], "570"), "unit.fx"),
    (_bad(["unit", "reference_tilt_deg"], [1]), "unit.reference_tilt_deg"),
    (_bad(["unit", "distortion"], [0.1]), "unit.distortion"),
    (_bad(["lighting"], 3), "lighting"),
    (_bad(["lighting"], {"sun": 1}), "lighting.sun"),
    (_bad(["lighting"], {"ambient_dn": -1}), "lighting.ambient_dn"),
    (_bad(["objects"], []), "objects"),
    (_bad(["objects", 0], "wall"), "objects[0]"),
    (_bad(["objects", 0, "type"], "cone"), "objects[0].type"),
    (_bad(["objects", 0, "name"], ""), "objects[0].name"),
    (_bad(["objects", 1, "name"], "wall"), "objects[1].name"),
    (_bad(["objects", 0, "normal"], [0, 0, 0]), "objects[0].normal"),
    (_bad(["objects", 0, "normal"], [0, 1]), "objects[0].normal"),
    (_bad(["objects", 0, "distance_m"], None, delete=True), "objects[0].distance_m"),
    (_bad(["objects", 0, "distance_m"], -1.0), "objects[0].distance_m"),
    (_bad(["objects", 1, "size_m"], [0.4, 0]), "objects[1].size_m"),
    (_bad(["objects", 1, "rotation"], [[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "objects[1].rotation"),
    (_bad(["objects", 1, "rotation"], "eye"), "objects[1].rotation"),
    (_bad(["objects", 3, "rotation"], [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "objects[3]"),
    (_bad(["objects", 3, "size_m"], [0.3, -0.2, 0.1]), "objects[3].size_m"),
    (_bad(["objects", 2, "radius_m"], 0), "objects[2].radius_m"),
    (_bad(["objects", 0, "material"], 1), "objects[0].material"),
    (_bad(["objects", 0, "material"], {"albedo": 1.5}), "objects[0].material.albedo"),
    (_bad(["objects", 1, "material", "texture"], "checker"), "objects[1].material.texture"),
    (_bad(["objects", 1, "material", "texture", "type"], "plaid"),
     "objects[1].material.texture.type"),
    (_bad(["objects", 1, "material", "texture", "squares"], [7]),
     "objects[1].material.texture.squares"),
    (_bad(["objects", 1, "material", "texture", "square_m"], 0),
     "objects[1].material.texture.square_m"),
    (_bad(["objects", 2, "material", "texture", "seed"], "x"),
     "objects[2].material.texture.seed"),
    (_bad(["shots"], {}), "shots"),
    (_bad(["shots", 0], 3), "shots[0]"),
    (_bad(["shots", 0, "object"], "nothing"), "shots[0].object"),
    (_bad(["shots", 0, "object"], "ball"), "shots[0].object"),
    (_bad(["frames"], 0), "frames"),
    (_bad(["reference"], "ball"), "reference"),
    (_bad(["name"], 3), "name"),
    (_bad(["objects", 3, "center_m"], [0, 0, float("nan")]), "objects[3].center_m"),
    (_bad(["colour"], "red"), "colour"),
    (_bad(["objects", 2, "center_m"], None, delete=True), "objects[2].center_m"),
]


@pytest.mark.parametrize(("doc", "field"), BAD_CASES)
def test_bad_scene_names_file_and_field(tmp_path, doc, field):
    path = tmp_path / "bad_scene.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(SceneError) as err:
        load_scene(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg


def test_top_level_and_file_errors(tmp_path):
    with pytest.raises(SceneError, match="top level"):
        parse_scene([1, 2], "list.json")
    with pytest.raises(SceneError, match="not found"):
        load_scene(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{\"format\": ")
    with pytest.raises(SceneError, match=r"broken\.json: not valid JSON \(line 1"):
        load_scene(broken)
    with pytest.raises(SceneError, match="cannot be read"):
        load_scene(tmp_path)  # a directory
    both = _bad(["objects", 1, "rotvec_deg"], [0, 0, 1])
    both["objects"][1]["rotation"] = np.eye(3).tolist()
    with pytest.raises(SceneError, match=r"objects\[1\]: give either"):
        parse_scene(both, "both.json")


def test_unit_overrides_and_sampling():
    p = PRESETS["astra"]
    u1, u2 = sample_unit(p, 1), sample_unit(p, 1)
    assert u1.deviations == u2.deviations  # deterministic per seed
    assert sample_unit(p, 2).deviations != u1.deviations
    lo, hi = p.reference_distance_error_m
    assert lo <= abs(u1.deviations["reference_distance_error_m"]) <= hi
    tilt = np.hypot(*u1.deviations["reference_tilt_deg"])
    assert p.reference_tilt_deg[0] <= tilt <= p.reference_tilt_deg[1]
    u = sample_unit(p, 1, {"fb_error": 0.0, "reference_distance_error_m": 0.0,
                           "reference_tilt_deg": [0.0, 0.0], "distortion": [-0.05, 0, 0, 0]})
    np.testing.assert_allclose(u.fb_firmware, u.fb_true)
    np.testing.assert_allclose(u.reference_distance_m, p.reference_distance_nominal_m)
    assert u.camera.distortion.model == "brown"
    # camera -> projector puts the projector centre at x = -baseline (DESIGN's t = [+b, 0, 0])
    c = u.camera_to_projector.center_in_a
    np.testing.assert_allclose(c, u.projector_center_m, atol=1e-12)
    assert c[0] < -0.07
    with pytest.raises(ValueError, match="unknown unit fields: wobble"):
        sample_unit(p, 1, {"wobble": 1})
