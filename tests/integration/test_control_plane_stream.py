"""The live stream: Server-Sent Events of a device's intents from the real pipeline, with the
token in the header or (for EventSource) in the query."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from orthosis.wire import keys
from orthosis.wire.messages import IntentMessage
from tests.integration.conftest import Collector, StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    MONITOR_TOKEN,
    StartControlPlane,
    bearer,
    start_pipeline,
)
from tests.integration.test_control_plane_config import wait_for_device

EVENTS = 30


def read_events(response: httpx.Response) -> list[tuple[str, dict[str, Any]]]:
    """The (event name, JSON data) of each SSE event until the server closes the stream."""
    events, name, data = [], "message", ""
    for line in response.iter_lines():
        if line.startswith("event:"):
            name = line.removeprefix("event:").strip()
        elif line.startswith("data:"):
            data += line.removeprefix("data:").strip()
        elif not line and data:
            events.append((name, json.loads(data)))
            name, data = "message", ""
    return events


def test_the_stream_delivers_the_devices_intents(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Callable[[str, type[Any]], Collector[Any]],
) -> None:
    published: Collector[IntentMessage] = collect(keys.intent(DEVICE), IntentMessage)
    start_pipeline(start_service, model_path)
    control_plane = start_control_plane()
    wait_for_device(control_plane, {"inference", "gateway", "motor_bridge"})
    url = f"{control_plane.base_url}/api/devices/{DEVICE}/stream"
    params = {"token": MONITOR_TOKEN, "max_events": str(EVENTS)}
    with httpx.stream("GET", url, params=params, timeout=60.0) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        events = read_events(response)
    assert len(events) == EVENTS
    assert {name for name, _ in events} == {"intent"}
    ticks = [data["tick"] for _, data in events]
    assert ticks == sorted(ticks)
    assert len(set(ticks)) == EVENTS
    # Each streamed item is what inference published for that tick.
    published.expect(lambda m: m.seq >= ticks[-1], what=f"intent of tick {ticks[-1]}")
    by_tick = {m.seq: m for m in published.seen}
    for _, data in events:
        intent = by_tick[data["tick"]]
        assert data["intent"] == intent.intent.name.lower()
        assert data["probabilities"] == intent.ensemble_probabilities
        assert data["model_version"] == intent.model_version
        assert data["sensor_time_ns"] == intent.sensor_time_ns
        assert data["motor_command"] in ("extend_tendon", "retract_tendon", None)
    assert events[-1][1]["motor_command"] is not None

    headers = bearer(MONITOR_TOKEN)
    with httpx.stream(
        "GET", url, params={"max_events": "1"}, headers=headers, timeout=60.0
    ) as response:
        assert len(read_events(response)) == 1
    assert httpx.get(url, timeout=10.0).status_code == 401
    assert (
        httpx.get(url, params={"token": "wrong-token-value-123"}, timeout=10.0).status_code == 401
    )
    missing = f"{control_plane.base_url}/api/devices/nobody/stream"
    assert httpx.get(missing, headers=headers, timeout=10.0).status_code == 404
