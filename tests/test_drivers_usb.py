"""USB discovery (fake devices), presets, udev rules, and the devices/udev-rules/record CLI."""

from __future__ import annotations

import itertools
import json
import math
import re
from dataclasses import dataclass

import numpy as np
import pytest
from test_drivers_freenect import HAVE_FAKENECT, ramp, write_fakenect_dump

from drivers import usb
from drivers.base import Backend, CaptureError, DeviceInfo
from drivers.presets import PRESETS, camera_from_fov, preset_camera, preset_for_usb
from slcapture.cli import main
from slcapture.cli.cmd_udev_rules import rules_text


@dataclass
class FakeUsb:
    idVendor: int  # pyusb's names
    idProduct: int
    bus: int
    address: int
    port_numbers: tuple = ()
    serial_number: str | None = None


def test_identify():
    assert usb.identify(0x2BC5, 0x0401).model == "Astra"
    assert usb.identify(0x2BC5, 0x0401).scheme == "openni2"
    assert usb.identify(0x045E, 0x02AE).scheme == "freenect"
    assert usb.identify(0x045E, 0x02B0) is None  # the Kinect's motor is not a camera
    assert usb.identify(0x045E, 0x0745) is None  # a Microsoft mouse
    assert usb.identify(0x2BC5, 0x0660).scheme == "uvc"  # newer Orbbec: UVC
    assert usb.identify(0x1D27, 0x0609).scheme == "openni2"
    assert usb.identify(0x8086, 0x0B07) is None


def test_discover_fake_bus():
    devices = [
        FakeUsb(0x2BC5, 0x0401, 1, 7, (2,), "17122730029"),
        FakeUsb(0x045E, 0x02B0, 1, 8, (3, 1)),  # Kinect motor: skipped
        FakeUsb(0x045E, 0x02AE, 1, 9, (3, 2), "A00362A09046123A"),
        FakeUsb(0x045E, 0x02AE, 2, 3, (1,)),
        FakeUsb(0x1D6B, 0x0002, 1, 1),  # a root hub
    ]
    denied = {"/dev/bus/usb/002/003"}
    found = usb.discover(devices, access=lambda node: node not in denied)
    assert [d.uri for d in found] == ["openni2://2bc5/0401@1/7", "freenect://0", "freenect://1"]
    astra, k0, k1 = found
    assert (astra.vendor, astra.model, astra.serial, astra.bus_path) == (
        "Orbbec", "Astra", "17122730029", "1-2")
    assert astra.accessible and k0.accessible and k0.serial == "A00362A09046123A"
    assert not k1.accessible and k1.serial == ""  # not read without permission
    assert "/dev/bus/usb/002/003" in k1.note and "slcapture udev-rules" in k1.note
    assert all(d.backend == "usb" for d in found)


def test_discover_real_bus_is_empty_here():
    ok, why = usb.usb_backend_status()
    if not ok:
        pytest.skip(why)
    assert usb.discover() == []  # no USB bus on this machine: enumerates without error


def test_libusb_missing(monkeypatch):
    import usb.backend.libusb1 as libusb1

    monkeypatch.setattr(libusb1, "get_backend", lambda *a, **k: None)
    with pytest.raises(usb.UsbUnavailable, match=r"libusb-1\.0 was not found"):
        usb.discover()
    ok, why = usb.usb_backend_status()
    assert not ok and "apt-get install libusb-1.0-0" in why


def test_enumeration_failure(monkeypatch):
    import usb.core as usb_core

    def fail(*a, **k):
        raise usb_core.USBError("Access denied (insufficient permissions)", errno=13)

    monkeypatch.setattr(usb_core, "find", fail)
    ok, why = usb.usb_backend_status()
    if not ok:
        pytest.skip(why)
    with pytest.raises(usb.UsbUnavailable, match="USB enumeration failed") as exc:
        usb.discover()
    assert exc.value.status == 13


def _rule_ids(text: str) -> list[tuple[int, int | None]]:
    out = []
    for line in text.splitlines():
        if not line.startswith('SUBSYSTEM=="usb"'):
            continue
        vid = re.search(r'ATTR\{idVendor\}=="([0-9a-f]{4})"', line)
        pid = re.search(r'ATTR\{idProduct\}=="([0-9a-f]{4})"', line)
        out.append((int(vid.group(1), 16), int(pid.group(1), 16) if pid else None))
    return out


def test_udev_rules_cover_every_known_camera():
    ids = _rule_ids(rules_text())
    assert ids
    for vid, pid in usb.KNOWN_PRODUCTS:
        assert (vid, None) in ids or (vid, pid) in ids, f"{vid:04x}:{pid:04x} has no udev rule"
    assert (0x045E, None) not in ids  # never all of Microsoft's devices


def test_udev_rules_command(capsys, tmp_path):
    assert main(["udev-rules"]) == 0
    assert capsys.readouterr().out == rules_text()
    out = tmp_path / "99-slcapture.rules"
    assert main(["udev-rules", "--output", str(out)]) == 0
    assert out.read_text() == rules_text()


# -- presets ---------------------------------------------------------------------------------


def test_presets():
    cam = preset_camera("kinect_v1", 320, 240)
    assert cam.fx == cam.fy == pytest.approx(290.0) and (cam.cx, cam.cy) == (159.5, 119.5)
    assert preset_for_usb(0x2BC5) == "astra" and preset_for_usb(None) == "generic"
    with pytest.raises(KeyError, match="known: astra"):
        preset_camera("kinect_v2", 640, 480)
    with pytest.raises(ValueError, match="must be positive"):
        PRESETS["astra"].camera(0, 480)
    # FOV round trip: the preset's own field of view gives back its focal length
    hfov = 2 * math.atan(320 / 570.0)
    vfov = 2 * math.atan(240 / 570.0)
    assert camera_from_fov(640, 480, hfov, vfov).fx == pytest.approx(570.0)
    with pytest.raises(ValueError, match="hfov_rad must be in"):
        camera_from_fov(640, 480, 0.0, vfov)


# -- slcapture devices -----------------------------------------------------------------------


def test_devices_command_text_and_json(capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "USB (pyusb + libusb-1.0):" in out and "openni2://" in out and "sim://" in out
    assert main(["devices", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["backends"]) == {"sim", "replay", "openni2", "freenect", "uvc"}
    for entry in report["backends"].values():
        assert entry["available"] or entry["reason"]


def test_devices_command_reports_failures(capsys, monkeypatch):
    import usb.backend.libusb1 as libusb1

    import drivers.base as base

    def broken():
        raise CaptureError("no permission to enumerate")

    monkeypatch.setattr(libusb1, "get_backend", lambda *a, **k: None)
    monkeypatch.setitem(base._BACKENDS, "uvc", Backend("uvc", lambda u: None, broken, "broken"))
    monkeypatch.setitem(base._BACKENDS, "freenect", Backend(
        "freenect", lambda u: None,
        lambda: [DeviceInfo("freenect://0", "freenect", "Microsoft", "Kinect v1",
                            accessible=False, note="fix the rules")], "kinect"))
    assert main(["devices", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["usb"]["available"] is False and "libusb-1.0" in report["usb"]["reason"]
    assert report["backends"]["uvc"]["reason"] == "listing failed: no permission to enumerate"
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "unavailable: libusb-1.0 was not found" in out
    assert "NOT ACCESSIBLE: fix the rules" in out


# -- slcapture record over the real drivers --------------------------------------------------


def test_record_openni2_dummy(tmp_path, capsys):
    pytest.importorskip("drivers.openni2", exc_type=ImportError)
    from drivers.storage import load_recording

    assert main(["record", "--device", "openni2://Dummy", "--out", str(tmp_path / "R"),
                 "--frames", "5"]) == 0
    rec = load_recording(tmp_path / "R")
    assert len(rec) == 5 and rec.camera.shape == (240, 320)
    frames = [rec.load_frame(i) for i in range(5)]
    assert all(f.ir is None and f.depth.shape == (240, 320) for f in frames)
    ts = [f.device_timestamp_s for f in frames]
    assert all(b > a for a, b in itertools.pairwise(ts))


@pytest.mark.skipif(not HAVE_FAKENECT, reason="fakenect not installed (apt install libfreenect0.5)")
def test_record_freenect_fakenect(tmp_path, monkeypatch, capsys):
    from drivers.freenect import raw_to_mm_standard
    from drivers.storage import load_recording

    dump = write_fakenect_dump(tmp_path / "dump", [ramp(800), ramp(800), ramp(850), ramp(900)])
    monkeypatch.setenv("FAKENECT_PATH", str(dump))
    assert main(["record", "--device", "freenect://0", "--out", str(tmp_path / "R"),
                 "--frames", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 3
    rec = load_recording(tmp_path / "R")
    f = rec.load_frame(0)
    assert f.depth_unit_m == 0.001 and 1150 <= f.depth[5, 5] <= 1200  # raw 800 in mm
    np.testing.assert_array_equal(rec.load_frame(2).depth, raw_to_mm_standard()[ramp(850)])
    assert f.extra["depth_conversion"] == "standard"
