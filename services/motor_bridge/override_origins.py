"""Who holds the emergency override of one device: the device's button, the therapists'
override, or both. Pure: ``press`` records one origin's state and says how the combined
override changed, with the notice that tells operators which origin did it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

from orthosis_services.bus.notice import Notice

OverrideOrigin = Literal["button", "therapist"]
OVERRIDE_ORIGINS: tuple[OverrideOrigin, ...] = get_args(OverrideOrigin)


@dataclass(frozen=True)
class OverrideChange:
    """One origin changed its state: whether the override was pressed (by any origin) before
    and after, and the notice that names the origin."""

    was_pressed: bool
    pressed: bool
    notice: Notice


class OverrideOrigins:
    """The set of origins pressing now; the override is pressed while it is not empty."""

    def __init__(self) -> None:
        self._pressing: set[OverrideOrigin] = set()

    @property
    def pressed(self) -> bool:
        return bool(self._pressing)

    @property
    def pressing(self) -> tuple[OverrideOrigin, ...]:
        """The origins pressing now, in the fixed order of ``OVERRIDE_ORIGINS``."""
        return tuple(origin for origin in OVERRIDE_ORIGINS if origin in self._pressing)

    def press(self, origin: OverrideOrigin, *, pressed: bool) -> OverrideChange | None:
        """``origin`` says it is ``pressed`` or released; None when that is its state already
        (each origin repeats its state, e.g. a button sending it periodically)."""
        if origin not in OVERRIDE_ORIGINS:
            # A typo here would silently be an origin nobody releases: refuse it loudly.
            raise ValueError(f"override origin {origin!r} is not one of {OVERRIDE_ORIGINS}")
        if pressed == (origin in self._pressing):
            return None
        was_pressed = self.pressed
        if pressed:
            self._pressing.add(origin)
        else:
            self._pressing.discard(origin)
        return OverrideChange(was_pressed, self.pressed, self._notice(origin, was_pressed))

    def _notice(self, origin: OverrideOrigin, was_pressed: bool) -> Notice:
        details: dict[str, object] = {"origin": origin, "pressed_by": list(self.pressing)}
        if not self.pressed:
            return Notice(
                "override_released", "info",
                f"override released ({origin}): extending tendon until the next fresh intent",
                details,
            )  # fmt: skip
        if not was_pressed:
            return Notice(
                "override_pressed", "warning", f"override pressed ({origin}): retracting tendon",
                details,
            )  # fmt: skip
        if origin in self._pressing:
            return Notice(
                "override_also_pressed", "warning",
                f"override pressed ({origin}) too: still retracting tendon", details,
            )  # fmt: skip
        # Not "released": the motor keeps retracting, and an operator must not think otherwise.
        return Notice(
            "override_still_pressed", "info",
            f"override released ({origin}) but still pressed ({', '.join(self.pressing)}): "
            "still retracting tendon",
            details,
        )  # fmt: skip
