"""USB discovery of known structured-light cameras (pyusb over libusb-1.0).

Discovery only looks: it lists the USB devices whose vendor and product ids
are known (Orbbec, PrimeSense, Microsoft Kinect v1), says which backend opens
each, and whether this user may open it. A device that is present but not
accessible (the usual case before udev rules are installed) is reported with
``accessible=False`` and the fix in ``note``; nothing is claimed or reset.

Known ids (see ``/work/shared/data/README.md``):

- Orbbec 0x2bc5: 0x0401 Astra, 0x0402 Astra S, 0x0403 Astra Pro, 0x0404 Astra
  Mini, 0x0407 Astra Mini S; other products as "Orbbec device" (UVC models).
- PrimeSense 0x1d27: 0x0600/0x0601 PS1080 (Carmine, Xtion); others as
  "PrimeSense device".
- Microsoft 0x045e: 0x02ae Kinect v1 camera, 0x02bf Kinect for Windows camera
  (0x02b0 motor and 0x02ad audio are not cameras and are skipped).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from drivers.base import CaptureError, DeviceInfo

__all__ = [
    "KNOWN_PRODUCTS",
    "KNOWN_VENDORS",
    "UDEV_FIX",
    "UsbUnavailable",
    "discover",
    "identify",
    "usb_backend_status",
]

log = logging.getLogger(__name__)

ORBBEC = 0x2BC5
PRIMESENSE = 0x1D27
MICROSOFT = 0x045E

KNOWN_VENDORS: dict[int, str] = {ORBBEC: "Orbbec", PRIMESENSE: "PrimeSense", MICROSOFT: "Microsoft"}

#: (vid, pid) → (model, backend scheme)
KNOWN_PRODUCTS: dict[tuple[int, int], tuple[str, str]] = {
    (ORBBEC, 0x0401): ("Astra", "openni2"),
    (ORBBEC, 0x0402): ("Astra S", "openni2"),
    (ORBBEC, 0x0403): ("Astra Pro", "openni2"),
    (ORBBEC, 0x0404): ("Astra Mini", "openni2"),
    (ORBBEC, 0x0407): ("Astra Mini S", "openni2"),
    (PRIMESENSE, 0x0600): ("PS1080 (Carmine 1.08 / Xtion)", "openni2"),
    (PRIMESENSE, 0x0601): ("PS1080 (Carmine 1.09 / Xtion Pro Live)", "openni2"),
    (MICROSOFT, 0x02AE): ("Kinect v1 camera", "freenect"),
    (MICROSOFT, 0x02BF): ("Kinect for Windows camera", "freenect"),
}

#: Microsoft products that are parts of a Kinect but not its camera
_NOT_CAMERAS = {(MICROSOFT, 0x02B0), (MICROSOFT, 0x02AD), (MICROSOFT, 0x02BB), (MICROSOFT, 0x02BE)}

UDEV_FIX = (
    "no permission to open it: install the udev rules "
    "(slcapture udev-rules | sudo tee /etc/udev/rules.d/99-slcapture.rules; "
    "sudo udevadm control --reload-rules; sudo udevadm trigger), add yourself to the "
    "'plugdev' group, then unplug and re-plug the camera"
)


class UsbUnavailable(CaptureError):
    """pyusb or its libusb-1.0 backend cannot be used on this machine."""


@dataclass(frozen=True)
class _Identified:
    vendor: str
    model: str
    scheme: str


def identify(vid: int, pid: int) -> _Identified | None:
    """Vendor, model and backend scheme of a known camera's ids; None if it is not one."""
    if (vid, pid) in _NOT_CAMERAS or vid not in KNOWN_VENDORS:
        return None
    if (vid, pid) in KNOWN_PRODUCTS:
        model, scheme = KNOWN_PRODUCTS[(vid, pid)]
        return _Identified(KNOWN_VENDORS[vid], model, scheme)
    if vid == MICROSOFT:  # Microsoft makes many things that are not cameras
        return None
    # Unknown Orbbec / PrimeSense products: newer Orbbec models are UVC cameras.
    scheme = "uvc" if vid == ORBBEC else "openni2"
    return _Identified(KNOWN_VENDORS[vid], f"{KNOWN_VENDORS[vid]} device 0x{pid:04x}", scheme)


def _default_backend():
    try:
        import usb.backend.libusb1
    except ImportError as exc:
        raise UsbUnavailable(f"pyusb is not installed ({exc}); pip install pyusb") from exc
    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        raise UsbUnavailable(
            "libusb-1.0 was not found; install it (Debian/Ubuntu: apt-get install libusb-1.0-0)"
        )
    return backend


def usb_backend_status() -> tuple[bool, str]:
    """``(True, "")`` when pyusb and libusb-1.0 work, else ``(False, why)``."""
    try:
        _default_backend()
    except UsbUnavailable as exc:
        return False, str(exc)
    return True, ""


def _device_node(bus: int, address: int) -> str:
    return f"/dev/bus/usb/{bus:03d}/{address:03d}"


def _node_accessible(path: str) -> bool:
    return os.access(path, os.R_OK | os.W_OK)


def discover(
    devices: Iterable | None = None,
    access: Callable[[str], bool] = _node_accessible,
) -> list[DeviceInfo]:
    """Known structured-light cameras on the USB bus, in bus order.

    ``devices`` (for tests) replaces pyusb's enumeration with objects carrying
    ``idVendor``, ``idProduct``, ``bus``, ``address`` and optionally
    ``port_numbers`` and ``serial_number``; ``access(node_path)`` decides
    whether the device node may be opened. Raises ``UsbUnavailable`` when
    pyusb/libusb cannot enumerate at all.
    """
    if devices is None:
        import usb.core

        backend = _default_backend()
        try:
            devices = list(usb.core.find(find_all=True, backend=backend))
        except usb.core.USBError as exc:
            raise UsbUnavailable(f"USB enumeration failed: {exc}", status=exc.errno) from exc
    found: list[DeviceInfo] = []
    kinect_index = 0
    for dev in devices:
        vid, pid = int(dev.idVendor), int(dev.idProduct)
        ident = identify(vid, pid)
        if ident is None:
            continue
        bus, address = int(dev.bus), int(dev.address)
        ports = getattr(dev, "port_numbers", None) or ()
        bus_path = f"{bus}-{'.'.join(str(p) for p in ports)}" if ports else f"{bus}:{address}"
        node = _device_node(bus, address)
        accessible = bool(access(node))
        serial = ""
        if accessible:
            serial = _read_serial(dev)
        if ident.scheme == "freenect":
            uri = f"freenect://{kinect_index}"
            kinect_index += 1
        elif ident.scheme == "openni2":
            # The PS1080 driver names its devices "vid/pid@bus/address".
            uri = f"openni2://{vid:04x}/{pid:04x}@{bus}/{address}"
        else:
            uri = f"uvc://{vid:04x}:{pid:04x}"
        found.append(
            DeviceInfo(
                uri=uri,
                backend="usb",
                vendor=ident.vendor,
                model=ident.model,
                serial=serial,
                vid=vid,
                pid=pid,
                bus_path=bus_path,
                accessible=accessible,
                note="" if accessible else f"{node}: {UDEV_FIX}",
            )
        )
    return found


def _read_serial(dev) -> str:
    """The USB serial string, or "" when the device has none or refuses (it is often unset)."""
    import usb.core

    try:
        serial = dev.serial_number  # pyusb reads the string descriptor here
    except (usb.core.USBError, ValueError, NotImplementedError) as exc:
        log.debug(
            "could not read the serial number of %04x:%04x: %s", dev.idVendor, dev.idProduct, exc
        )
        return ""
    return serial if isinstance(serial, str) else ""
