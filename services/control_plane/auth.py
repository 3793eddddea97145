"""Bearer tokens and roles: who may read (therapist, monitor) and who may write (therapist),
as FastAPI dependencies, and the refusal of empty or placeholder secrets outside development.

Tokens come from a file of ``role name token`` lines and/or ``role:name:token`` entries of
``ORTHOSIS_CONTROL_PLANE_TOKENS``; they are compared in constant time.
"""

from __future__ import annotations

import hmac
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel

from orthosis_services.control_plane.errors import InsecureSecretError, TokenFileError

MIN_TOKEN_CHARACTERS = 16
# Words of values people paste from examples; a token containing one is refused. Six letters
# or more, so that a random token contains one by chance with odds below 1e-7.
_PLACEHOLDERS = ("changeme", "change-me", "change_me", "placeholder", "replace", "example",
                 "secret", "password")  # fmt: skip


class Role(StrEnum):
    THERAPIST = "therapist"
    MONITOR = "monitor"


@dataclass(frozen=True)
class Principal:
    name: str
    role: Role


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer of the API other than validation errors (422)."""

    detail: str


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries of the given error codes."""
    descriptions = {
        401: "missing or unknown bearer token",
        403: "the token's role may not do this",
        404: "unknown device or snapshot",
        409: "conflict with the current state",
        502: "the pipeline answered with something unusable, or the bus refused to publish",
        504: "the pipeline did not confirm in time",
    }
    return {code: {"model": ErrorBody, "description": descriptions[code]} for code in codes}


READ_ERRORS = error_responses(401)
WRITE_ERRORS = error_responses(401, 403)


class TokenRegistry:
    """Token → principal. Built once at start; read-only afterwards (safe from any thread)."""

    def __init__(self, entries: Iterable[tuple[str, Principal]]) -> None:
        self._entries = list(entries)
        seen: set[str] = set()
        for token, _principal in self._entries:
            if token in seen:
                raise TokenFileError("the same token is given to two principals")
            seen.add(token)

    def principal(self, token: str) -> Principal | None:
        found = None
        for known, principal in self._entries:
            # Compare against every entry so the time taken does not say which one matched.
            if hmac.compare_digest(known.encode(), token.encode()):
                found = principal
        return found

    def __len__(self) -> int:
        return len(self._entries)


def parse_token_entry(entry: str, separator: str | None, where: str) -> tuple[str, Principal]:
    """``role name token`` (file) or ``role:name:token`` (environment) → (token, principal)."""
    parts = entry.split(separator, 2) if separator else entry.split(None, 2)
    if len(parts) != 3 or not all(part.strip() for part in parts):
        raise TokenFileError(f"{where}: expected role, name and token, got {len(parts)} part(s)")
    role, name, token = (part.strip() for part in parts)
    try:
        return token, Principal(name=name, role=Role(role))
    except ValueError:
        raise TokenFileError(
            f"{where}: role {role!r} is not one of {', '.join(r.value for r in Role)}"
        ) from None


def read_tokens_file(path: Path) -> list[tuple[str, Principal]]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as error:
        raise TokenFileError(f"cannot read tokens file {str(path)!r}: {error}") from None
    return [
        parse_token_entry(line, None, f"{path}:{number}")
        for number, line in enumerate(lines, start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]


def insecurity(token: str) -> str | None:
    """Why ``token`` is not fit for production, or None."""
    if len(token) < MIN_TOKEN_CHARACTERS:
        return f"shorter than {MIN_TOKEN_CHARACTERS} characters"
    lowered = token.lower()
    for placeholder in _PLACEHOLDERS:
        if placeholder in lowered:
            return f"looks like a placeholder (contains {placeholder!r})"
    if len(set(token)) < 6:
        return "too few distinct characters"
    return None


def build_registry(
    tokens_file: Path | None, environment_entries: list[str], *, development: bool
) -> TokenRegistry:
    """The registry from the file and the environment; outside development, refuse an empty
    registry and any weak token with ``InsecureSecretError`` naming the principal."""
    entries = read_tokens_file(tokens_file) if tokens_file is not None else []
    entries += [
        parse_token_entry(entry, ":", f"ORTHOSIS_CONTROL_PLANE_TOKENS entry {index}")
        for index, entry in enumerate(environment_entries, start=1)
    ]
    if not development:
        if not entries:
            raise InsecureSecretError(
                "no tokens configured: give --tokens-file or ORTHOSIS_CONTROL_PLANE_TOKENS "
                "(or --development, never in a clinic)"
            )
        for token, principal in entries:
            reason = insecurity(token)
            if reason is not None:
                raise InsecureSecretError(
                    f"the token of {principal.role.value} {principal.name!r} is {reason}; "
                    "generate one with: python -c 'import secrets; print(secrets.token_urlsafe())'"
                )
    return TokenRegistry(entries)


def generate_token() -> str:
    return secrets.token_urlsafe(24)


# --- FastAPI dependencies ---------------------------------------------------------------------

_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <token>")


def registry_of(request: Request) -> TokenRegistry:
    registry: TokenRegistry = request.app.state.token_registry
    return registry


def _unauthorised(text: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail=text, headers={"WWW-Authenticate": "Bearer"}
    )


def _authenticate(request: Request, token: str | None) -> Principal:
    if not token:
        raise _unauthorised("missing bearer token (Authorization: Bearer <token>)")
    principal = registry_of(request).principal(token)
    if principal is None:
        raise _unauthorised("unknown bearer token")
    return principal


def require_reader(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Principal:
    """Any known token: therapists and monitors may read."""
    return _authenticate(request, credentials.credentials if credentials else None)


def require_therapist(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Principal:
    """A therapist's token: only therapists may change anything."""
    principal = _authenticate(request, credentials.credentials if credentials else None)
    if principal.role is not Role.THERAPIST:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            detail=f"{principal.role.value} {principal.name!r} may only read; "
            "changes need a therapist's token",
        )
    return principal


def require_stream_reader(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    token: Annotated[
        str | None, Query(description="the bearer token, for EventSource (cannot send headers)")
    ] = None,
) -> Principal:
    """A reader by header or, for the event stream only, by ``?token=``."""
    return _authenticate(request, credentials.credentials if credentials else token)


ReaderDep = Annotated[Principal, Depends(require_reader)]
TherapistDep = Annotated[Principal, Depends(require_therapist)]
StreamReaderDep = Annotated[Principal, Depends(require_stream_reader)]
