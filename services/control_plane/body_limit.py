"""A limit on request bodies, enforced before the application reads them: a body larger than
the limit is answered with a JSON 413 naming the limit, after reading at most the limit (a
declared ``Content-Length`` over it is refused without reading at all). Without it FastAPI
reads a body whole before validation says 422, so one 50 MB request costs 50 MB of memory."""

from __future__ import annotations

import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodySizeLimit:
    """ASGI middleware: bodies of at most ``max_bytes`` reach ``app`` unchanged (buffered,
    then replayed); larger ones are answered 413 here."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await self._refuse(send, f"declares {declared} bytes")
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away: pass that on
                await self.app(scope, _replay(None, message, receive), send)
                return
            body = message.get("body", b"")
            size += len(body)
            if size > self.max_bytes:
                await self._refuse(send, f"sent more than {self.max_bytes} bytes")
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        await self.app(scope, _replay(b"".join(chunks), None, receive), send)

    async def _refuse(self, send: Send, what: str) -> None:
        detail = f"request body too large: it {what}; the limit is {self.max_bytes} bytes"
        body = json.dumps({"detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # malformed: the server or the app answers it
    return None


def _replay(body: bytes | None, final: Message | None, receive: Receive) -> Receive:
    """A ``receive`` that gives the buffered ``body`` as one message (or ``final``), then
    waits on the server's own ``receive``: a streamed or file response listens there for the
    client going away, so it must not hear a disconnect that did not happen."""
    pending: list[Message] = []
    if body is not None:
        pending.append({"type": "http.request", "body": body, "more_body": False})
    if final is not None:
        pending.append(final)

    async def replayed() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replayed
