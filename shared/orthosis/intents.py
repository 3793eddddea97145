"""The three intent classes and the two motor commands, with the paper's intent→command rule."""

from enum import IntEnum

import numpy as np
from numpy.typing import NDArray


class Intent(IntEnum):
    """User intent; the integer values are the lab's ``gt`` column codes."""

    RELAX = 0
    OPEN = 1
    CLOSE = 2


class MotorCommand(IntEnum):
    """What the motor does with the tendon.

    ``RETRACT_TENDON`` extends the fingers (hand opens); ``EXTEND_TENDON`` gives slack so the
    user can flex the fingers (hand closes).
    """

    EXTEND_TENDON = 0
    RETRACT_TENDON = 1


N_CLASSES = 3
INITIAL_INTENT = Intent.RELAX
INITIAL_MOTOR_COMMAND = MotorCommand.EXTEND_TENDON


def next_motor_command(intent: Intent, previous: MotorCommand) -> MotorCommand:
    """Paper, Sec. IV: open → retract, close → extend, relax → repeat the previous command."""
    if intent == Intent.OPEN:
        return MotorCommand.RETRACT_TENDON
    if intent == Intent.CLOSE:
        return MotorCommand.EXTEND_TENDON
    return previous


def motor_commands(
    intents: NDArray[np.integer], initial: MotorCommand = INITIAL_MOTOR_COMMAND
) -> NDArray[np.int8]:
    """Vectorised ``next_motor_command`` over a stream of intents, shape (n,) → (n,)."""
    intents = np.asarray(intents)
    n = intents.shape[0]
    # Forward-fill the last non-relax intent; before the first one the initial command holds.
    decisive = intents != Intent.RELAX
    last_index = np.where(decisive, np.arange(n), -1)
    np.maximum.accumulate(last_index, out=last_index)
    commands = np.full(n, int(initial), dtype=np.int8)
    has = last_index >= 0
    held = intents[last_index[has]]
    commands[has] = np.where(
        held == Intent.OPEN, MotorCommand.RETRACT_TENDON, MotorCommand.EXTEND_TENDON
    )
    return commands
