"""Ending the life of declared Zenoh entities (subscribers, publishers, tokens) safely."""

from __future__ import annotations

import logging
from typing import Protocol

import zenoh

logger = logging.getLogger(__name__)


class Undeclarable(Protocol):
    def undeclare(self) -> object: ...


def undeclare_quietly(entity: Undeclarable) -> None:
    """Undeclare ``entity``; after the session closed that is a no-op, not an error."""
    try:
        entity.undeclare()
    except zenoh.ZError as error:
        logger.debug("undeclare after session close: %s", error)
