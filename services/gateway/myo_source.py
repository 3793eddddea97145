"""The Myo armband over Bluetooth LE as a gateway source. bleak (the ``myo`` extra) runs its
asyncio loop in a thread of its own; notifications are decoded there, in arrival order, and
handed to the gateway's thread through a queue; a lost link is reported and reconnected."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import queue
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from orthosis_services.gateway.myo_protocol import (
    COMMAND_UUID,
    EMG_DATA_UUIDS,
    FIRMWARE_VERSION_UUID,
    NEVER_SLEEP,
    NORMAL_SLEEP,
    PROTOCOL_MAJOR,
    SAMPLES_PER_NOTIFICATION,
    START_RAW_EMG,
    STOP_STREAMING,
    EmgDecoder,
    FirmwareVersion,
    MyoError,
    MyoProtocolError,
    decode_firmware_version,
)
from orthosis_services.gateway.sources import EmgReading, Reading, Severity, SourceReport

if TYPE_CHECKING:
    from bleak.backends.device import BLEDevice

logger = logging.getLogger(__name__)

READ_TIMEOUT_S = 0.1  # how soon a waiting thread notices a stop
RECONNECT_INTERVAL_S = 2.0
FAREWELL_TIMEOUT_S = 2.0  # for the commands that let the armband sleep again, at the end
JOIN_TIMEOUT_S = 5.0


class MyoUnavailableError(MyoError):
    """The Myo source cannot run here: bleak, its Bluetooth library, is not installed."""


class MyoNotFoundError(MyoError, OSError):
    """No armband answered (not advertising, out of range, switched off)."""


NotificationCallback = Callable[[Any, bytearray], None]


class MyoLink(Protocol):
    """A connected armband: what the source uses of a ``bleak.BleakClient``."""

    @property
    def is_connected(self) -> bool: ...

    async def read_gatt_char(self, char_specifier: str) -> bytearray: ...

    async def write_gatt_char(self, char_specifier: str, data: bytes, response: bool) -> None: ...

    async def start_notify(self, char_specifier: str, callback: NotificationCallback) -> None: ...

    async def disconnect(self) -> None: ...


Connector = Callable[[Callable[[], object]], Awaitable[MyoLink]]
"""Finds and connects the armband, calling its argument (from the loop) when the link
drops; raises when the armband cannot be reached."""


def bleak_connector(
    address: str | None = None,
    *,
    name: str | None = None,
    scan_timeout_s: float = 10.0,
    connect_timeout_s: float = 20.0,
) -> Connector:
    """A ``Connector`` through bleak, to the armband at ``address`` (a Bluetooth address; a
    CoreBluetooth UUID on macOS) or to the first one advertising ``name``."""
    if (address is None) == (name is None):
        raise ValueError("give the armband's address or its advertised name (one of them)")
    try:
        # Imported here: bleak is an optional extra, and importing it costs a D-Bus probe.
        from bleak import BleakClient, BleakScanner  # noqa: PLC0415
    except ImportError as error:
        raise MyoUnavailableError(
            "the Myo source needs bleak: install the 'myo' extra "
            "(pip install 'orthosis[myo]', or uv sync --extra myo)"
        ) from error

    async def connect(on_drop: Callable[[], object]) -> MyoLink:
        target: BLEDevice | str
        if name is not None:
            found = await BleakScanner.find_device_by_name(name, timeout=scan_timeout_s)
            if found is None:
                raise MyoNotFoundError(
                    f"no armband advertising as {name!r} within {scan_timeout_s:g} s"
                )
            target = found
        else:
            assert address is not None
            target = address

        def dropped(_client: BleakClient) -> None:
            on_drop()

        client = BleakClient(target, dropped, timeout=connect_timeout_s)
        await client.connect()
        return client

    return connect


@dataclass(frozen=True)
class _Problem:
    reason: str
    text: str
    count: int


@dataclass(frozen=True)
class _Notice:
    kind: str
    text: str
    severity: Severity


@dataclass(frozen=True)
class _Failure:
    error: Exception


_Item = EmgReading | _Problem | _Notice | _Failure


class MyoSource:
    """Raw EMG (200 Hz, kind ``raw``) from one Myo armband, with the decoder's sensor time.

    ``readings`` starts the Bluetooth thread: connect (and retry every
    ``reconnect_interval_s`` while the armband is absent: one ``myo_unreachable`` warning),
    read the firmware version (``myo_connected`` notice; ``myo_firmware_unknown`` if its
    interface is not myohw.h's), switch sleeping off, subscribe to EmgData0..3, start raw
    EMG. A dropped link is a ``myo_disconnected`` error notice, then the same again until
    ``stop``. At the end, streaming stops and the armband may sleep again.

    Problems (``SourceReport.problem``, counted in ``problems`` by samples):
    ``wrong_length``, ``unknown_characteristic`` (a bad notification, dropped),
    ``notifications_lost`` (a gap in the rotation), ``emg_clock_behind`` (the counter was
    moved on, see ``EmgDecoder``).
    """

    live = True

    def __init__(
        self,
        connect: Connector,
        *,
        description: str = "Myo armband",
        clock: Callable[[], int] = time.monotonic_ns,
        reconnect_interval_s: float = RECONNECT_INTERVAL_S,
    ) -> None:
        self._connect = connect
        self.description = description
        self._clock = clock
        self._reconnect_interval_s = reconnect_interval_s
        self.problems: dict[str, int] = {}
        self.firmware: FirmwareVersion | None = None
        self._decoder = EmgDecoder()
        # Unbounded: the gateway publishes as fast as the armband sends (200 readings a
        # second), so the queue only ever holds what arrived during one publish.
        self._queue: queue.Queue[_Item] = queue.Queue()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[Reading]:
        if self._thread is not None:
            raise MyoError(f"{self.description}: readings() can run only once per source")
        self._thread = threading.Thread(
            target=self._run_link, args=(stop,), name=f"bluetooth {self.description}", daemon=True
        )
        self._thread.start()
        try:
            while not stop.is_set():
                try:
                    item = self._queue.get(timeout=READ_TIMEOUT_S)
                except queue.Empty:
                    continue
                if isinstance(item, EmgReading):
                    yield item
                elif isinstance(item, _Problem):
                    self.problems[item.reason] = self.problems.get(item.reason, 0) + item.count
                    report.problem(item.reason, item.text)
                elif isinstance(item, _Notice):
                    report.notice(item.kind, item.text, severity=item.severity)
                else:
                    raise MyoError(
                        f"{self.description}: the Bluetooth thread failed: {item.error}"
                    ) from item.error
        finally:
            self.close()

    def close(self) -> None:
        self._closing.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(JOIN_TIMEOUT_S)
            if thread.is_alive():
                logger.warning("%s: the Bluetooth thread did not end in time", self.description)

    # --- the Bluetooth thread --------------------------------------------------------------

    def _stopping(self, stop: threading.Event) -> bool:
        return stop.is_set() or self._closing.is_set()

    def _notice(self, kind: str, text: str, severity: Severity = "info") -> None:
        self._queue.put(_Notice(kind, f"{self.description}: {text}", severity))

    def _run_link(self, stop: threading.Event) -> None:
        try:
            asyncio.run(self._serve(stop))
        except Exception as error:  # a fault of ours, not of the link: end the source
            logger.exception("%s: Bluetooth thread failed", self.description)
            self._queue.put(_Failure(error))

    async def _serve(self, stop: threading.Event) -> None:
        loop = asyncio.get_running_loop()
        unreachable_reported = False
        while not self._stopping(stop):
            dropped = asyncio.Event()
            try:
                # Bound to this attempt's event: a late callback of an old link sets only its own.
                link = await self._connect(
                    functools.partial(loop.call_soon_threadsafe, dropped.set)
                )
            # Each OS's backend fails in its own way (BleakError, TimeoutError, OSError,
            # D-Bus errors): any of them means "not reachable now, try again".
            except Exception as error:
                if not unreachable_reported:
                    self._notice(
                        "myo_unreachable",
                        f"cannot connect ({error or type(error).__name__}); retrying every "
                        f"{self._reconnect_interval_s:g} s",
                        "warning",
                    )
                    unreachable_reported = True
                await self._pause(stop)
                continue
            unreachable_reported = False
            cause = "the link dropped"
            try:
                await self._stream(link, dropped, stop)
            except Exception as error:  # as above: the link failed mid-setup or mid-stream
                cause = f"the link failed: {error or type(error).__name__}"
            finally:
                await self._release(link, stop)
            if self._stopping(stop):
                return
            self._notice("myo_disconnected", f"{cause}: no EMG until it is back", "error")
            self._decoder.resume()
            await self._pause(stop)

    async def _stream(self, link: MyoLink, dropped: asyncio.Event, stop: threading.Event) -> None:
        firmware = decode_firmware_version(bytes(await link.read_gatt_char(FIRMWARE_VERSION_UUID)))
        self.firmware = firmware
        self._notice("myo_connected", f"connected, firmware {firmware}")
        if firmware.major != PROTOCOL_MAJOR:
            self._notice(
                "myo_firmware_unknown",
                f"firmware {firmware} is not of the interface this source implements "
                f"(major version {PROTOCOL_MAJOR}): its EMG may not decode",
                "warning",
            )
        await link.write_gatt_char(COMMAND_UUID, NEVER_SLEEP, response=True)
        for index, uuid in enumerate(EMG_DATA_UUIDS):
            await link.start_notify(uuid, self._notification_handler(index))
        # Subscribed before streaming starts, so the first notifications are not missed.
        await link.write_gatt_char(COMMAND_UUID, START_RAW_EMG, response=True)
        while link.is_connected and not dropped.is_set() and not self._stopping(stop):
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(dropped.wait(), READ_TIMEOUT_S)

    async def _release(self, link: MyoLink, stop: threading.Event) -> None:
        """Best effort: at the end, stop streaming and let the armband sleep; disconnect."""
        if self._stopping(stop) and link.is_connected:
            for command in (STOP_STREAMING, NORMAL_SLEEP):
                try:
                    await asyncio.wait_for(
                        link.write_gatt_char(COMMAND_UUID, command, response=True),
                        FAREWELL_TIMEOUT_S,
                    )
                except Exception as error:  # the armband may be gone already
                    logger.debug("%s: command %s not sent: %s", self.description, command, error)
        try:
            await asyncio.wait_for(link.disconnect(), FAREWELL_TIMEOUT_S)
        except Exception as error:
            logger.debug("%s: disconnect failed: %s", self.description, error)

    async def _pause(self, stop: threading.Event) -> None:
        loop = asyncio.get_running_loop()
        until = loop.time() + self._reconnect_interval_s
        while not self._stopping(stop) and loop.time() < until:
            await asyncio.sleep(min(READ_TIMEOUT_S, max(0.0, until - loop.time())))

    def _notification_handler(self, index: int) -> NotificationCallback:
        def handle(_characteristic: Any, data: bytearray) -> None:
            self._on_notification(index, bytes(data), self._clock())

        return handle

    def _on_notification(self, index: int, data: bytes, received_ns: int) -> None:
        try:
            decoded = self._decoder.decode(index, data, received_ns)
        except MyoProtocolError as error:
            self._queue.put(_Problem(error.reason, error.text, 1))
            return
        if decoded.lost_samples:
            notifications = decoded.lost_samples // SAMPLES_PER_NOTIFICATION
            self._queue.put(
                _Problem(
                    "notifications_lost",
                    f"{notifications} EMG notification(s) lost ({decoded.lost_samples} "
                    f"samples) before EmgData{index}",
                    decoded.lost_samples,
                )
            )
        if decoded.skipped_samples:
            self._queue.put(
                _Problem(
                    "emg_clock_behind",
                    f"the EMG sample counter fell behind the host clock: sensor time moved on "
                    f"by {decoded.skipped_samples} samples",
                    decoded.skipped_samples,
                )
            )
        for reading in decoded.readings:
            self._queue.put(reading)
