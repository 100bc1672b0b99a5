"""Open devices by URI and discover what is attached.

Each backend lives in its own module and registers its scheme on import.
A backend whose import fails (its native library or Python binding is
missing) is left out, and ``unavailable_backends()`` says why.
"""

from __future__ import annotations

import importlib

from drivers.base import Camera, DeviceInfo, DeviceNotFound, parse_uri, registered_backends

__all__ = ["BACKEND_MODULES", "list_devices", "open_device", "unavailable_backends"]

#: scheme → module that implements it
BACKEND_MODULES: dict[str, str] = {
    "sim": "drivers.sim",
    "replay": "drivers.replay",
    "openni2": "drivers.openni2",
    "freenect": "drivers.freenect",
    "uvc": "drivers.uvc",
}

_unavailable: dict[str, str] = {}
_loaded = False


def _load_backends() -> None:
    global _loaded
    if _loaded:
        return
    for scheme, module in BACKEND_MODULES.items():
        try:
            importlib.import_module(module)
        except (ImportError, OSError) as exc:
            _unavailable[scheme] = f"{type(exc).__name__}: {exc}"
    _loaded = True


def unavailable_backends() -> dict[str, str]:
    """Scheme → why its backend could not be loaded."""
    _load_backends()
    return dict(_unavailable)


def open_device(uri: str) -> Camera:
    """A closed ``Camera`` for ``uri``; call ``open()``/``start()`` or use it as a context
    manager."""
    _load_backends()
    scheme, _, _ = parse_uri(uri)
    backends = registered_backends()
    if scheme not in backends:
        if scheme in _unavailable:
            raise DeviceNotFound(
                f"{uri}: the {scheme} backend is unavailable ({_unavailable[scheme]})"
            )
        raise DeviceNotFound(
            f"{uri}: unknown scheme {scheme!r}; known: {', '.join(sorted(BACKEND_MODULES))}"
        )
    return backends[scheme].opener(uri)


def list_devices() -> list[DeviceInfo]:
    """Everything every loaded backend can see (may be empty)."""
    _load_backends()
    found: list[DeviceInfo] = []
    for backend in registered_backends().values():
        found.extend(backend.lister())
    return found
