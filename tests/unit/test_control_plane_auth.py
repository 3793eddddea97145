"""Tokens and roles of the control plane: parsing, refusal of weak secrets outside
development, lookup by token."""

from __future__ import annotations

from pathlib import Path

import pytest

from orthosis_services.control_plane.auth import (
    Principal,
    Role,
    build_registry,
    generate_token,
    insecurity,
)
from orthosis_services.control_plane.errors import InsecureSecretError, TokenFileError

STRONG = "Zq8r-N1m4Kx0pW7vT2sY"


def test_tokens_from_a_file_and_the_environment_name_their_principals(tmp_path: Path) -> None:
    tokens = tmp_path / "tokens.txt"
    tokens.write_text(f"# comment\n\ntherapist alice {STRONG}\n")
    other = generate_token()
    registry = build_registry(tokens, [f"monitor:screen:{other}"], development=False)
    assert registry.principal(STRONG) == Principal("alice", Role.THERAPIST)
    assert registry.principal(other) == Principal("screen", Role.MONITOR)
    assert registry.principal(STRONG + "x") is None
    assert len(registry) == 2


@pytest.mark.parametrize(
    ("token", "reason"),
    [
        ("", "shorter than 16"),
        ("short", "shorter than 16"),
        ("changeme-changeme-changeme", "placeholder"),
        ("my-SECRET-value-1234", "placeholder"),
        ("aaaaaaaaaaaaaaaaaaaaaaaa", "too few distinct"),
    ],
)
def test_weak_tokens_are_refused_outside_development(token: str, reason: str) -> None:
    found = insecurity(token)
    assert found is not None
    assert reason in found
    if token:
        with pytest.raises(InsecureSecretError, match="therapist 'alice'"):
            build_registry(None, [f"therapist:alice:{token}"], development=False)
        assert len(build_registry(None, [f"therapist:alice:{token}"], development=True)) == 1


def test_no_tokens_at_all_is_refused_outside_development() -> None:
    with pytest.raises(InsecureSecretError, match="no tokens configured"):
        build_registry(None, [], development=False)
    assert len(build_registry(None, [], development=True)) == 0


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ("therapist:alice", "expected role, name and token"),
        (f"admin:root:{STRONG}", "role 'admin' is not one of therapist, monitor"),
    ],
)
def test_malformed_entries_say_what_is_wrong(entry: str, message: str) -> None:
    with pytest.raises(TokenFileError, match=message):
        build_registry(None, [entry], development=True)


def test_a_token_given_twice_is_refused(tmp_path: Path) -> None:
    with pytest.raises(TokenFileError, match="same token"):
        build_registry(None, [f"therapist:a:{STRONG}", f"monitor:b:{STRONG}"], development=False)
    assert insecurity(generate_token()) is None
