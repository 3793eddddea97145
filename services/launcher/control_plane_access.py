"""What ``orthosis up`` gives the control plane and prints for the therapist: a fresh
development token (in a file only the user can read), the database that keeps config and
snapshots across runs, and the page's URL with the token in its fragment."""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path

THERAPIST_NAME = "developer"


@dataclass(frozen=True)
class ControlPlaneAccess:
    port: int
    token: str
    tokens_file: Path
    database: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    @property
    def page_url(self) -> str:
        # In the fragment: browsers never send it to a server or put it in access logs.
        return f"{self.url}#token={self.token}"


def prepare_access(state_root: Path, port: int) -> ControlPlaneAccess:
    """A new therapist token for this run, written to ``<state>/control-plane/tokens``
    (mode 0600; raises ``OSError``); the database lives beside it."""
    directory = state_root / "control-plane"
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    tokens_file = directory / "tokens"
    descriptor = os.open(tokens_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as tokens:
        tokens.write(f"therapist {THERAPIST_NAME} {token}\n")
    return ControlPlaneAccess(port, token, tokens_file, directory / "control-plane.sqlite3")
