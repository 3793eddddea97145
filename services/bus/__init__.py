"""The thin layer every service stands on: Zenoh config from CLI/env, typed subscriptions
handled in the service's own thread with bad input rejected and reported, typed publishing
with an explicit delivery class per topic, presence tokens, start-up queries, and a runtime
that opens (and closes) the one session and stops cleanly on SIGINT/SIGTERM.

A service in full (see ``orthosis_services.motor_bridge`` for a real one)::

    import argparse, threading
    import zenoh
    from pydantic_settings import BaseSettings, SettingsConfigDict
    from orthosis.wire import keys
    from orthosis.wire.messages import FeatureVector, IntentMessage
    from orthosis_services import bus

    class EchoSettings(BaseSettings):
        model_config = SettingsConfigDict(env_prefix="ORTHOSIS_ECHO_")
        device: str = "d1"

    def serve(session: zenoh.Session, settings: EchoSettings, stop: threading.Event) -> None:
        reporter = bus.RejectionReporter("echo", bus.EventPublisher(session))
        intents = bus.TypedPublisher(
            session, keys.intent(settings.device), IntentMessage, bus.Delivery.CONTROL_STREAM
        )

        def on_features(received: bus.Received[FeatureVector]) -> None:
            ...  # runs in this thread; raise bus.InputRejectedError(reason, text) to reject
            intents.put(...)

        with bus.Inbox(session, reporter) as inbox:
            inbox.subscribe(keys.features(settings.device), FeatureVector, on_features)
            with bus.Presence(session, "echo", [settings.device]):  # ready
                while not stop.is_set():
                    inbox.dispatch(timeout_s=0.01)  # never blocks longer: timers stay on time
                    reporter.flush()
        intents.close()

    def main(argv: list[str] | None = None) -> int:
        parser = argparse.ArgumentParser(argument_default=argparse.SUPPRESS)
        parser.add_argument("--device")
        bus.add_service_arguments(parser)  # --connect/--listen/--mode/..., --settings-file
        args = parser.parse_args(argv)
        settings = bus.settings_from_args(EchoSettings, args)
        bus.configure_logging(getattr(args, "log_level", "INFO"))
        return bus.run_service(
            "echo", bus.bus_settings_from_args(args), lambda s, stop: serve(s, settings, stop)
        )

Tests and the launcher wait for readiness with
``bus.wait_for_presence(session, [keys.alive("d1", "echo")], timeout_s=10)``.
"""

from orthosis_services.bus.errors import (
    BusConnectionError,
    InputRejectedError,
    PresenceTimeoutError,
    ServiceError,
)
from orthosis_services.bus.presence import Presence, wait_for_presence
from orthosis_services.bus.publisher import Delivery, EventPublisher, TypedPublisher, publish
from orthosis_services.bus.query import query_into
from orthosis_services.bus.rejections import RejectionCounter, RejectionKey, RejectionReporter
from orthosis_services.bus.sequence import SequenceGuard, SequenceViolation
from orthosis_services.bus.service_runtime import (
    Serve,
    add_service_arguments,
    configure_logging,
    open_session,
    parse_service_settings,
    run_service,
    settings_from_args,
    stop_on_signals,
)
from orthosis_services.bus.settings_loading import UnknownSettingError, load_settings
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
    "BusConnectionError",
    "BusSettings",
    "Delivery",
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
    "Subscription",
    "TypedPublisher",
    "UnknownSettingError",
    "add_bus_arguments",
    "add_service_arguments",
    "bus_settings_from_args",
    "configure_logging",
    "load_settings",
    "make_zenoh_config",
    "open_session",
    "parse_service_settings",
    "publish",
    "query_into",
    "run_service",
    "settings_from_args",
    "stop_on_signals",
    "topic_of",
    "wait_for_presence",
]
