"""``/devices/{device}/stream``: Server-Sent Events of a device's intents, probabilities and
motor commands, for the page and for scripts (event name ``intent``, JSON ``data``)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse

from orthosis_services.control_plane.api_models import StreamItem
from orthosis_services.control_plane.auth import StreamReaderDep, error_responses
from orthosis_services.control_plane.pipeline_link import PipelineLink

KEEP_ALIVE_S = 15.0
# How often a waiting stream checks whether the server is stopping.
POLL_S = 0.5


def stream_router(link: PipelineLink) -> APIRouter:
    router = APIRouter(tags=["stream"])

    @router.get(
        "/devices/{device}/stream",
        summary="Live intents as Server-Sent Events (token by header or ?token=)",
        response_class=StreamingResponse,
        responses={
            200: {
                "description": "`event: intent` with `data:` one JSON StreamItem per tick",
                "content": {"text/event-stream": {"schema": StreamItem.model_json_schema()}},
            },
            **error_responses(401, 404),
        },
    )
    async def stream(
        device: str,
        _who: StreamReaderDep,
        max_events: Annotated[
            int | None, Query(ge=1, le=1_000_000, description="close after this many events")
        ] = None,
    ) -> StreamingResponse:
        link.check_device(device)
        client = link.hub.join(device, asyncio.get_running_loop())

        async def events() -> AsyncIterator[str]:
            sent, last_write = 0, time.monotonic()
            try:
                yield ": stream of " + device + "\n\n"
                while not link.stopping and (max_events is None or sent < max_events):
                    try:
                        item = await asyncio.wait_for(client.queue.get(), POLL_S)
                    except TimeoutError:
                        if time.monotonic() - last_write >= KEEP_ALIVE_S:
                            last_write = time.monotonic()
                            yield ": keep-alive\n\n"
                        continue
                    sent += 1
                    last_write = time.monotonic()
                    yield f"event: intent\ndata: {item.model_dump_json()}\n\n"
            finally:
                link.hub.leave(client)

        return StreamingResponse(
            events(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    return router
