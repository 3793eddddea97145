"""The Myo source's thread and queue with a stand-in for bleak's client (no Bluetooth here):
the commands it writes and when, readings in sensor-time order, problems counted, a dropped
link reported and reconnected, and a clear error when bleak is missing."""

from __future__ import annotations

import asyncio
import struct
import sys
import threading
from collections.abc import Callable
from typing import Any

import pytest

from orthosis_services.gateway.cli import close_sources, open_sources
from orthosis_services.gateway.myo_protocol import (
    COMMAND_UUID,
    EMG_DATA_UUIDS,
    FIRMWARE_VERSION_UUID,
    NEVER_SLEEP,
    NORMAL_SLEEP,
    START_RAW_EMG,
    STOP_STREAMING,
)
from orthosis_services.gateway.myo_source import (
    MyoLink,
    MyoSource,
    MyoUnavailableError,
    NotificationCallback,
    bleak_connector,
)
from orthosis_services.gateway.settings import GatewaySettings
from orthosis_services.gateway.sources import EmgReading

MS = 1_000_000
HOST_START_NS = 50_000 * MS


class HostClock:
    """The host's receive time as the source reads it; the armband sets it per notification."""

    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns


class FakeArmband:
    """A Myo as far as the source sees one through bleak: it answers the firmware read,
    records writes and subscriptions, and once raw EMG is switched on sends its script of
    (characteristic index, bytes, host ms) from the source's own event loop; then, if told
    to, it drops the link."""

    def __init__(
        self, clock: HostClock, script: list[tuple[int, bytes, int]], *, drop: bool
    ) -> None:
        self.clock, self.script, self.drop = clock, script, drop
        self.log: list[tuple[str, str, bytes]] = []
        self.callbacks: dict[str, NotificationCallback] = {}
        self.connected = True
        self.on_drop: Callable[[], object] = lambda: None

    @property
    def is_connected(self) -> bool:
        return self.connected

    async def read_gatt_char(self, char_specifier: str) -> bytearray:
        self.log.append(("read", char_specifier, b""))
        assert char_specifier == FIRMWARE_VERSION_UUID
        return bytearray(struct.pack("<4H", 1, 5, 1970, 2))

    async def write_gatt_char(self, char_specifier: str, data: bytes, response: bool) -> None:
        assert response
        self.log.append(("write", char_specifier, bytes(data)))
        if data == START_RAW_EMG:
            asyncio.get_running_loop().call_soon(self._send)

    async def start_notify(self, char_specifier: str, callback: NotificationCallback) -> None:
        self.log.append(("notify", char_specifier, b""))
        self.callbacks[char_specifier] = callback

    async def disconnect(self) -> None:
        self.log.append(("disconnect", "", b""))
        self.connected = False

    def _send(self) -> None:
        for index, data, host_ms in self.script:
            self.clock.now_ns = HOST_START_NS + host_ms * MS
            self.callbacks[EMG_DATA_UUIDS[index]](object(), bytearray(data))
        if self.drop:
            self.connected = False
            self.on_drop()


class FakeConnector:
    """Hands out its armbands in turn; ``None`` in the list is an armband out of reach."""

    def __init__(self, armbands: list[FakeArmband | None]) -> None:
        self.armbands = armbands
        self.attempts = 0

    async def __call__(self, on_drop: Callable[[], object]) -> MyoLink:
        armband = self.armbands[min(self.attempts, len(self.armbands) - 1)]
        self.attempts += 1
        if armband is None:
            raise OSError("org.bluez.Error.Failed: le-connection-abort-by-local")
        armband.on_drop = on_drop
        return armband


class RecordingReport:
    def __init__(self) -> None:
        self.problems: list[str] = []
        self.notices: list[tuple[str, str]] = []

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        self.problems.append(reason)

    def notice(self, kind: str, text: str, *, severity: str = "info") -> None:
        self.notices.append((kind, severity))


def emg(value: int) -> bytes:
    return struct.pack("16b", *([value] * 8), *([-value] * 8))


@pytest.mark.timeout(30)
def test_the_source_streams_reports_and_reconnects() -> None:
    clock = HostClock()
    first = FakeArmband(
        clock,
        [(0, emg(1), 0), (1, emg(2), 10), (2, emg(3)[:15], 20), (3, emg(4), 30), (0, emg(5), 40)],
        drop=True,
    )
    second = FakeArmband(clock, [(2, emg(6), 2_000), (3, emg(7), 2_010)], drop=False)
    connect = FakeConnector([first, None, second])
    source = MyoSource(connect, description="Myo test", clock=clock, reconnect_interval_s=0.01)
    stop, report = threading.Event(), RecordingReport()
    readings: list[EmgReading] = []
    for reading in source.readings(stop, report):
        assert isinstance(reading, EmgReading)
        readings.append(reading)
        if len(readings) == 12:
            stop.set()

    times = [r.sensor_time_ns // MS for r in readings]
    # 20, 25: the malformed notification on EmgData2, counted as lost when EmgData3 came.
    assert times == [0, 5, 10, 15, 30, 35, 40, 45, 2_000, 2_005, 2_010, 2_015]
    assert [r.emg[0] for r in readings[::2]] == [1.0, 2.0, 4.0, 5.0, 6.0, 7.0]
    assert [r.emg[7] for r in readings[1::2]] == [-1.0, -2.0, -4.0, -5.0, -6.0, -7.0]
    assert {r.kind for r in readings} == {"raw"}
    assert report.problems == ["wrong_length", "notifications_lost"]
    assert source.problems == {"wrong_length": 1, "notifications_lost": 2}
    assert report.notices == [
        ("myo_connected", "info"),
        ("myo_disconnected", "error"),
        ("myo_unreachable", "warning"),
        ("myo_connected", "info"),
    ]
    assert str(source.firmware) == "1.5.1970 (hardware REV-D)"
    assert connect.attempts == 3

    # Subscribed to EmgData0..3 before raw EMG is switched on, sleep off first.
    setup = [
        ("read", FIRMWARE_VERSION_UUID, b""),
        ("write", COMMAND_UUID, NEVER_SLEEP),
        *[("notify", uuid, b"") for uuid in EMG_DATA_UUIDS],
        ("write", COMMAND_UUID, START_RAW_EMG),
    ]
    assert first.log == [*setup, ("disconnect", "", b"")]
    # Stopped: streaming off, the armband may sleep again, then disconnected.
    assert second.log == [
        *setup,
        ("write", COMMAND_UUID, STOP_STREAMING),
        ("write", COMMAND_UUID, NORMAL_SLEEP),
        ("disconnect", "", b""),
    ]
    source.close()  # again: harmless


def test_without_bleak_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "bleak", None)  # what an install without the extra sees
    with pytest.raises(MyoUnavailableError, match=r"install the 'myo' extra"):
        bleak_connector("C8:2F:40:11:22:33")


def test_the_connector_wants_an_address_or_a_name() -> None:
    with pytest.raises(ValueError, match="address or its advertised name"):
        bleak_connector()
    with pytest.raises(ValueError, match="address or its advertised name"):
        bleak_connector("C8:2F:40:11:22:33", name="Myo")
    assert callable(bleak_connector(name="Myo"))  # nothing connects before it is awaited


def test_gateway_settings_for_the_myo() -> None:
    addresses = ["C8:2F:40:11:22:33", "D1:00:00:00:00:01"]
    settings = GatewaySettings(devices=["d1", "d2"], source="myo", myo_addresses=addresses)
    assert settings.myo_addresses == ["C8:2F:40:11:22:33", "D1:00:00:00:00:01"]
    wrong: list[tuple[dict[str, Any], str]] = [
        ({"devices": ["d1", "d2"], "source": "myo", "myo_addresses": ["A"]}, "one --myo-address"),
        ({"devices": ["d1"], "source": "myo", "myo_addresses": ["A"], "pacing": "lockstep"},
         "cannot hold back a live Myo"),
        ({"devices": ["d1"], "source": "simulated", "myo_addresses": ["A"]},
         "--myo-address is only for source myo"),
    ]  # fmt: skip
    for fields, message in wrong:
        with pytest.raises(ValueError, match=message):
            GatewaySettings(**fields)


def test_the_gateway_opens_a_myo_source_per_device_without_connecting() -> None:
    addresses = ["C8:2F:40:11:22:33", "D1:00:00:00:00:01"]
    settings = GatewaySettings(devices=["d1", "d2"], source="myo", myo_addresses=addresses)
    sources = open_sources(settings)
    try:
        assert {device: type(s) for device, s in sources.items()} == {
            "d1": MyoSource, "d2": MyoSource,
        }  # fmt: skip
        assert sources["d2"].description == "Myo D1:00:00:00:00:01"
        assert all(s.live for s in sources.values())
    finally:
        close_sources(sources)
