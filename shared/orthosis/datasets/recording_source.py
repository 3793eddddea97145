"""Recording sources by name: a lab CSV, a MyoDisCo or a Côté-Allard session folder, each
optionally narrowed by ``#key=value`` selectors — what ``orthosis evaluate`` accepts.

Syntax: ``PATH[#key=value]...`` with keys

- ``reps=0-2`` MyoDisCo repetitions (inclusive ranges and lists: ``0-2,7``; default all);
- ``cycles=0`` Côté-Allard cycles 0–3 (same syntax; default all four);
- ``seconds=0-30`` the ticks in ``[start, end)`` seconds after the recording's first tick,
  ``seconds=30-`` from 30 s to the end; any source.

``#`` needs no shell quoting inside a word, and a path that exists as written is taken
literally. Unknown, repeated or inapplicable keys are errors, never ignored.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.datasets.myoarmband import is_myoarmband_session, load_myoarmband_session
from orthosis.datasets.myodisco import is_myodisco_session, load_myodisco_session
from orthosis.datasets.roam_csv import load_roam_csv
from orthosis.errors import InvalidInputError
from orthosis.recording import Recording

SOURCE_HELP = (
    "a lab .csv, a MyoDisCo session folder (S<n>/day1, S<n>/day2, S<n>/positions/<1-4>) or a "
    "Côté-Allard session folder (<subject>/training0, Test0, Test1), optionally narrowed by "
    "#key=value selectors: #reps=0-2 (MyoDisCo repetitions, lists like 0-2,7), #cycles=0 "
    "(Côté-Allard cycles 0-3), #seconds=0-30 (ticks in [0 s, 30 s) from the start; "
    "#seconds=30- to the end). Examples: .../myodisco/S1/day1#reps=0-2, "
    ".../myoarmband/Male0/training0#cycles=0, .../jx_00.csv#seconds=0-30"
)
SELECTOR_KEYS = ("reps", "cycles", "seconds")
_RANGE_ITEM = re.compile(r"(\d+)(?:-(\d+))?")


@dataclass(frozen=True)
class SourceSelector:
    """A parsed source: the path and the selectors given (None where absent)."""

    path: Path
    reps: tuple[int, ...] | None = None
    cycles: tuple[int, ...] | None = None
    seconds: tuple[float, float] | None = None  # [start, end), end may be math.inf
    suffix: str = field(default="", compare=False)  # the selectors as written, for names


def parse_index_ranges(key: str, text: str) -> tuple[int, ...]:
    """``"0-2,7"`` → ``(0, 1, 2, 7)``: inclusive ranges and single indices, in order."""
    indices: list[int] = []
    for item in text.split(","):
        match = _RANGE_ITEM.fullmatch(item.strip())
        if match is None:
            raise InvalidInputError(f"selector {key}={text!r}: {item!r} is not N or N-M")
        first = int(match[1])
        last = int(match[2]) if match[2] is not None else first
        if last < first:
            raise InvalidInputError(f"selector {key}={text!r}: range {item!r} runs backwards")
        indices.extend(range(first, last + 1))
    if len(set(indices)) != len(indices):
        raise InvalidInputError(f"selector {key}={text!r} names an index twice")
    return tuple(indices)


def _parse_seconds(text: str) -> tuple[float, float]:
    start_text, dash, end_text = text.partition("-")
    try:
        if not dash:
            raise ValueError
        start = float(start_text)
        end = float(end_text) if end_text.strip() else math.inf
    except ValueError:
        raise InvalidInputError(
            f"selector seconds={text!r}: expected START-END or START- in seconds, e.g. 0-30"
        ) from None
    if not (math.isfinite(start) and start >= 0 and end > start):
        raise InvalidInputError(f"selector seconds={text!r}: need 0 <= START < END")
    return start, end


def parse_source(text: str) -> SourceSelector:
    """Split ``PATH#key=value...`` into a ``SourceSelector``."""
    if Path(text).exists() or "#" not in text:
        return SourceSelector(Path(text))
    path_text, *parts = text.split("#")
    values: dict[str, str] = {}
    for part in parts:
        key, equals, value = part.partition("=")
        if key not in SELECTOR_KEYS or not equals:
            known = ", ".join(f"{k}=…" for k in SELECTOR_KEYS)
            raise InvalidInputError(f"{text}: {part!r} is not a selector; use {known}")
        if key in values:
            raise InvalidInputError(f"{text}: selector {key!r} is given twice")
        values[key] = value
    return SourceSelector(
        path=Path(path_text),
        reps=parse_index_ranges("reps", values["reps"]) if "reps" in values else None,
        cycles=parse_index_ranges("cycles", values["cycles"]) if "cycles" in values else None,
        seconds=_parse_seconds(values["seconds"]) if "seconds" in values else None,
        suffix="".join(f"#{key}={value}" for key, value in values.items()),
    )


def load_source(source: str | os.PathLike[str]) -> Recording:
    """Load and narrow a source (module docstring); the recording is named after the
    session (``S1/day1``, ``Male0/Test0``, the CSV's stem) plus the selectors given."""
    selector = parse_source(os.fspath(source))
    path = selector.path
    if not path.exists():
        raise InvalidInputError(f"{path}: no such file or folder")
    if path.is_file() and path.suffix.lower() == ".csv":
        _refuse(selector, ("reps", "cycles"), "a lab .csv")
        recording = load_roam_csv(path)
        recording = replace(recording, name=recording.name + selector.suffix)
    elif is_myodisco_session(path):
        _refuse(selector, ("cycles",), "a MyoDisCo folder")
        recording = load_myodisco_session(
            path, selector.reps, name=_session_name(path) + selector.suffix
        )
    elif is_myoarmband_session(path):
        _refuse(selector, ("reps",), "a Côté-Allard folder")
        recording = load_myoarmband_session(
            path, selector.cycles, name=_session_name(path) + selector.suffix
        )
    else:
        raise InvalidInputError(
            f"{path}: not a recording source (expected a lab .csv, a MyoDisCo folder of "
            "R_<rep>_C_<cls>_EMG.csv or a Côté-Allard folder of classe_<i>.dat)"
        )
    if selector.seconds is not None:
        recording = time_window(recording, *selector.seconds)
    return recording


def time_window(recording: Recording, start_s: float, end_s: float) -> Recording:
    """The ticks ``start_s <= t − t₀ < end_s`` (t₀ the first tick's time); name unchanged."""
    elapsed = (recording.tick_time_ns - recording.tick_time_ns[0]) / 1e9  # ns → s
    inside = np.flatnonzero((elapsed >= start_s) & (elapsed < end_s))
    if inside.size == 0:
        raise InvalidInputError(
            f"recording {recording.name!r}: the window {start_s:g}-{end_s:g} s selects no tick "
            f"(it lasts {recording.n_ticks * TICK_PERIOD_NS / 1e9:.2f} s)"
        )
    return tick_range(recording, int(inside[0]), int(inside[-1]) + 1, recording.name)


def tick_range(recording: Recording, start: int, stop: int, name: str) -> Recording:
    """Ticks ``[start, stop)`` of ``recording`` (copies, never views) as a recording ``name``."""
    if not 0 <= start < stop <= recording.n_ticks:
        raise InvalidInputError(
            f"recording {recording.name!r}: tick range {start}..{stop} is empty or outside "
            f"its {recording.n_ticks} ticks"
        )
    labels = recording.labels
    return Recording(
        name=name,
        tick_time_ns=recording.tick_time_ns[start:stop].copy(),
        features=recording.features[start:stop].copy(),
        feature_names=recording.feature_names,
        labels=None if labels is None else labels[start:stop].copy(),
    )


def _session_name(path: Path) -> str:
    """``…/S1/day1`` → ``S1/day1``, ``…/S1/positions/3`` → ``S1/positions/3``."""
    resolved = path.resolve()
    parts = resolved.parts[-3:] if resolved.parent.name == "positions" else resolved.parts[-2:]
    return "/".join(parts)


def _refuse(selector: SourceSelector, keys: tuple[str, ...], kind: str) -> None:
    for key in keys:
        if getattr(selector, key) is not None:
            raise InvalidInputError(f"{selector.path}: selector {key!r} does not apply to {kind}")
