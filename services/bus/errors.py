"""The root exception of the services and the few errors the bus layer raises on purpose."""

from __future__ import annotations


class ServiceError(Exception):
    """Root of every error a service raises on purpose."""


class BusConnectionError(ServiceError):
    """The Zenoh session could not be opened (for a client: no router at the endpoints)."""


class PresenceTimeoutError(ServiceError, TimeoutError):
    """Expected liveliness tokens did not all appear before the deadline, or (``unreachable``)
    their services did not all answer a query over the data path."""

    def __init__(self, missing: list[str], timeout_s: float, *, unreachable: bool = False) -> None:
        noun = "services unreachable" if unreachable else "liveliness tokens still missing"
        super().__init__(f"{noun} after {timeout_s:g} s: {', '.join(sorted(missing))}")
        self.missing = sorted(missing)


class InputRejectedError(ServiceError):
    """Raised by a message handler to reject a well-formed message it cannot accept.

    The inbox counts, logs and reports it exactly like a malformed payload, under ``reason``.
    """

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason
        self.text = text
