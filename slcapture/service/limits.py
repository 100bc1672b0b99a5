"""A request-body size limit enforced while the body arrives (before any parser spools it).

Starlette's multipart parser writes an upload to a temporary file before the
route runs, so a route's own check would come after the disk filled up. This
ASGI middleware answers 413 at once when ``Content-Length`` is too large and
stops reading a streamed (chunked) body as soon as it passes the limit.
"""

from __future__ import annotations

import json

__all__ = ["BodyLimit"]


class _TooLarge(Exception):
    """The request body passed the configured limit (answered with a 413)."""


class BodyLimit:
    """ASGI middleware: bodies above ``max_bytes`` get the service's 413 error."""

    def __init__(self, app, max_bytes: int, upload_limit_bytes: int | None = None) -> None:
        self.app = app
        self.max_bytes = max_bytes
        #: the limit people are told (the upload's; the body may be a little larger: multipart)
        self.upload_limit_bytes = upload_limit_bytes or max_bytes

    def _message(self) -> bytes:
        from slcapture.service.files import megabytes

        return json.dumps({"error": {
            "status": 413, "code": "too_large",
            "message": "the request body exceeds the upload limit of "
                       f"{megabytes(self.upload_limit_bytes)} (SLCAPTURE_MAX_UPLOAD_BYTES)",
            "details": None}}).encode()

    async def _reject(self, send) -> None:
        body = self._message()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > self.max_bytes:
                    await self._reject(send)
                    return
        received = 0
        exceeded = False
        rejected = False

        async def limited_receive():
            nonlocal received, exceeded
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    exceeded = True
                    raise _TooLarge
            return message

        async def guarded_send(message):
            # whatever the app answers to a body cut short (FastAPI: a 400), the client gets 413
            nonlocal rejected
            if not exceeded:
                await send(message)
            elif not rejected:
                rejected = True
                await self._reject(send)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except _TooLarge:
            if not rejected:
                await self._reject(send)
