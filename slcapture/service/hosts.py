"""The ``Host`` header checked against the names this server answers to (DNS rebinding).

A page on ``attacker.example`` whose name is re-pointed at 127.0.0.1 could
otherwise drive an open (loopback, keyless) server from the victim's browser:
its requests carry ``Host: attacker.example``. Allowed are the loopback names
(``localhost``, ``127.0.0.0/8``, ``::1``), the address the server listens on
(unless a wildcard such as ``0.0.0.0``) and every ``--allowed-host``
(``SLCAPTURE_ALLOWED_HOSTS``): an exact name, ``*.example.org`` for its
subdomains, or ``*`` for any. Anything else is a 400 ``bad_host``.
"""

from __future__ import annotations

import json

from slcapture.service.settings import is_loopback

__all__ = ["TrustedHosts", "host_name"]

_WILDCARDS = {"0.0.0.0", "::", "[::]", ""}


def host_name(header: str) -> str:
    """The name of a ``Host`` header without its port (``[::1]:8000`` → ``::1``), lower case."""
    h = header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h[1:]
    if h.count(":") == 1:
        return h.split(":", 1)[0]
    return h  # a bare IPv6 address or a plain name


class TrustedHosts:
    """ASGI middleware: requests whose ``Host`` is not allowed get the service's 400."""

    def __init__(self, app, listen_host: str, allowed: list[str]) -> None:
        self.app = app
        self.names = {host_name(a) for a in allowed if not a.startswith("*")}
        self.suffixes = tuple(a[1:].lower() for a in allowed if a.startswith("*."))
        self.any = "*" in allowed
        listen = host_name(listen_host)
        if listen not in _WILDCARDS:
            self.names.add(listen)

    def allows(self, header: str) -> bool:
        name = host_name(header)
        if not name:
            return False
        return (self.any or is_loopback(name) or name in self.names
                or (bool(self.suffixes) and name.endswith(self.suffixes)))

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        header = ""
        for name, value in scope.get("headers", ()):
            if name == b"host":
                header = value.decode("latin-1")
                break
        if self.allows(header):
            await self.app(scope, receive, send)
            return
        body = json.dumps({"error": {
            "status": 400, "code": "bad_host",
            "message": f"this server does not answer to the host name {header!r}; start it "
                       "with --allowed-host NAME to add one (loopback names are always allowed)",
            "details": None}}).encode()
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})
            return
        await send({"type": "http.response.start", "status": 400,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
