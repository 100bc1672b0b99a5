"""``slcapture devices [--json]`` — everything this machine can capture from, and what it cannot.

Lists known structured-light cameras on the USB bus (pyusb), the devices each
backend sees (OpenNI2, libfreenect, UVC, and the ``sim://`` presets), which
schemes are available, and why a backend is not (library missing, no
permission). Exits 0 also when there is nothing to list; ``--json`` prints::

    {"usb": {"available": true, "reason": "", "devices": [DeviceInfo...]},
     "backends": {"openni2": {"available": true, "reason": "", "description": "...",
                              "devices": [DeviceInfo...]}, ...}}
"""

from __future__ import annotations

import argparse
import json
import logging

from drivers.base import CaptureError, DeviceInfo, registered_backends
from drivers.registry import BACKEND_MODULES, unavailable_backends

__all__ = ["collect", "register"]

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "devices",
        help="list cameras and capture backends",
        description="List attached cameras (USB, OpenNI2, libfreenect, UVC), simulated devices, "
        "and why a backend is unavailable.",
    )
    p.add_argument("--json", action="store_true", help="print JSON to stdout")
    p.set_defaults(handler=run)


def collect() -> dict:
    """The ``--json`` document: USB discovery and every backend's state and devices."""
    from drivers import usb

    report: dict = {"usb": {"available": True, "reason": "", "devices": []}, "backends": {}}
    try:
        report["usb"]["devices"] = [d.to_dict() for d in usb.discover()]
    except usb.UsbUnavailable as exc:
        report["usb"].update(available=False, reason=str(exc))
    missing = unavailable_backends()
    backends = registered_backends()
    for scheme in BACKEND_MODULES:
        entry = {
            "available": scheme in backends,
            "reason": missing.get(scheme, ""),
            "description": "",
            "devices": [],
        }
        if scheme in backends:
            b = backends[scheme]
            entry["description"] = b.description
            try:
                entry["devices"] = [d.to_dict() for d in b.lister()]
            except (CaptureError, OSError) as exc:
                entry["reason"] = f"listing failed: {exc}"
        elif not entry["reason"]:
            entry["reason"] = "not loaded"
        report["backends"][scheme] = entry
    return report


def _line(d: dict) -> str:
    ids = (
        f"{d['vid']:04x}:{d['pid']:04x}"
        if d.get("vid") is not None and d.get("pid") is not None
        else ""
    )
    parts = [d["uri"], " ".join(p for p in (d["vendor"], d["model"]) if p)]
    if ids:
        parts.append(ids)
    if d.get("serial"):
        parts.append(f"serial {d['serial']}")
    if d.get("bus_path"):
        parts.append(f"at {d['bus_path']}")
    text = "  ".join(p for p in parts if p)
    if not d.get("accessible", True):
        text += f"\n      NOT ACCESSIBLE: {d['note']}"
    elif d.get("note"):
        text += f"  ({d['note']})"
    return "    " + text


def run(args: argparse.Namespace) -> int:
    report = collect()
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    usb_part = report["usb"]
    print("USB (pyusb + libusb-1.0):")
    if not usb_part["available"]:
        print(f"    unavailable: {usb_part['reason']}")
    elif not usb_part["devices"]:
        print("    no known structured-light camera attached")
    for d in usb_part["devices"]:
        print(_line(d))
    print("Backends:")
    for scheme, entry in report["backends"].items():
        state = "available" if entry["available"] else "UNAVAILABLE"
        print(f"  {scheme + '://':<12}{state}  {entry['description'] or entry['reason']}")
        if entry["available"] and entry["reason"]:
            print(f"    {entry['reason']}")
        for d in entry["devices"]:
            print(_line(DeviceInfo(**d).to_dict()))
        if entry["available"] and not entry["devices"] and not entry["reason"]:
            print("    (no devices)")
    return 0
