"""The thin layer every service stands on: Zenoh config from CLI/env, typed subscriptions
handled in the service's own thread with bad input rejected and reported, typed publishing
with an explicit delivery class per topic, presence tokens, start-up queries, and a runtime
that opens (and closes) the one session and stops cleanly on SIGINT/SIGTERM.

A service in full (see ``orthosis_services.motor_bridge`` for a real one)::

    import threading
    import zenoh
    from pydantic import Field
    from pydantic_settings import SettingsConfigDict
    from orthosis.wire import keys
    from orthosis.wire.messages import FeatureVector, IntentMessage
    from orthosis_services import bus

    class EchoSettings(bus.DeviceServiceSettings):  # --device, --event-interval-s, --log-level
        model_config = SettingsConfigDict(env_prefix="ORTHOSIS_ECHO_")
        gain: float = Field(1.0, description="what the echo multiplies by")  # --gain, ..._GAIN

    class Echo:
        def __init__(self, session: zenoh.Session, settings: EchoSettings) -> None:
            self._session, self._settings = session, settings

        def serve(self, stop: threading.Event) -> None:
            session, device = self._session, self._settings.devices[0]
            reporter = bus.RejectionReporter("echo", bus.EventPublisher(session))
            batches = bus.BatchSink(session, "echo")  # a stream travels in batches too
            intents = bus.StreamPublisher(session, batches, keys.intent(device), IntentMessage)

            def on_features(received: bus.Received[FeatureVector]) -> None:
                ...  # runs in this thread; raise bus.InputRejectedError(reason, text) to reject
                intents.put(...)

            with bus.Inbox(session, reporter) as inbox:
                inbox.subscribe(keys.features(device), FeatureVector, on_features)
                with bus.Presence(session, "echo", [device]):  # ready
                    while not stop.is_set():
                        inbox.dispatch(timeout_s=0.01)  # never blocks longer: timers on time
                        batches.flush()  # the round's intents, one batch for all devices
                        reporter.flush()
            intents.close()

    def main(argv: list[str] | None = None) -> int:
        # Flags from EchoSettings' fields, plus --connect/--listen/--mode/..., --settings-file.
        parser = bus.service_parser(EchoSettings, "echo", "Echo features as intents.")
        return bus.run_settings_service(parser, argv, EchoSettings, "echo", Echo)

Tests and the launcher wait for readiness with
``bus.wait_for_presence(session, [keys.alive("d1", "echo")], timeout_s=10)``.
"""

from orthosis_services.bus.errors import (
    BusConnectionError,
    InputRejectedError,
    PresenceTimeoutError,
    ServiceError,
)
from orthosis_services.bus.presence import Presence, wait_for_presence, wait_until_reachable
from orthosis_services.bus.publisher import Delivery, EventPublisher, TypedPublisher, publish
from orthosis_services.bus.query import query_into
from orthosis_services.bus.rejections import RejectionCounter, RejectionKey, RejectionReporter
from orthosis_services.bus.sequence import (
    AnySequence,
    SequenceGuard,
    SequenceViolation,
    UncheckedTopics,
)
from orthosis_services.bus.service_runtime import (
    Serve,
    Serving,
    add_service_arguments,
    configure_logging,
    open_session,
    parse_service_settings,
    run_service,
    run_settings_service,
    service_parser,
    stop_on_signals,
)
from orthosis_services.bus.service_settings import (
    DeviceServiceSettings,
    ServiceSettings,
    StreamServiceSettings,
    add_settings_arguments,
    cli_flag,
    environment_only,
    settings_from_args,
)
from orthosis_services.bus.settings_loading import UnknownSettingError, load_settings
from orthosis_services.bus.stream_publisher import BatchSink, StreamPublisher
from orthosis_services.bus.typed_subscriber import (
    Inbox,
    Precedence,
    Received,
    Subscription,
    topic_of,
)
from orthosis_services.bus.zenoh_config import (
    DEFAULT_ENDPOINT,
    BusSettings,
    add_bus_arguments,
    bus_settings_from_args,
    make_zenoh_config,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "AnySequence",
    "BatchSink",
    "BusConnectionError",
    "BusSettings",
    "Delivery",
    "DeviceServiceSettings",
    "EventPublisher",
    "Inbox",
    "InputRejectedError",
    "Precedence",
    "Presence",
    "PresenceTimeoutError",
    "Received",
    "RejectionCounter",
    "RejectionKey",
    "RejectionReporter",
    "SequenceGuard",
    "SequenceViolation",
    "Serve",
    "ServiceError",
    "ServiceSettings",
    "Serving",
    "StreamPublisher",
    "StreamServiceSettings",
    "Subscription",
    "TypedPublisher",
    "UncheckedTopics",
    "UnknownSettingError",
    "add_bus_arguments",
    "add_service_arguments",
    "add_settings_arguments",
    "bus_settings_from_args",
    "cli_flag",
    "configure_logging",
    "environment_only",
    "load_settings",
    "make_zenoh_config",
    "open_session",
    "parse_service_settings",
    "publish",
    "query_into",
    "run_service",
    "run_settings_service",
    "service_parser",
    "settings_from_args",
    "stop_on_signals",
    "topic_of",
    "wait_for_presence",
    "wait_until_reachable",
]
