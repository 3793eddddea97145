"""The per-tick kernels and a small end-to-end stream, checked against hand-derived values."""

from __future__ import annotations

import numpy as np
import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.batch import run_stream
from orthosis.algorithm.ensemble import (
    NO_LABEL,
    combine,
    entropy,
    fit_ensemble,
    oracle_labels,
    threshold_intents,
)
from orthosis.algorithm.streaming import DeviceStream
from orthosis.intents import Intent, MotorCommand, motor_commands, next_motor_command


def column(*rows: list[float]) -> np.ndarray:
    """(η, 3) probabilities → (η, 3, 1): one tick."""
    return np.array(rows, dtype=np.float64)[:, :, None]


def test_entropy_is_base_three_with_zero_log_zero() -> None:
    got = entropy(column([1, 0, 0], [1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0]))[:, 0]
    np.testing.assert_allclose(got, [0.0, 1.0, np.log(2) / np.log(3)], atol=1e-15)


def test_combine_keeps_the_divisor_eta() -> None:
    filtered = column([0.9, 0.1, 0.0], [0.2, 0.3, 0.5], [0.0, 0.8, 0.2])
    got = combine(filtered, np.array([[0.1], [0.7], [0.5]]), 0.6)[:, 0]
    np.testing.assert_allclose(got, [0.9 / 3, 0.9 / 3, 0.2 / 3])


def test_combine_falls_back_to_the_mean_of_all() -> None:
    filtered = column([0.9, 0.1, 0.0], [0.2, 0.3, 0.5])
    got = combine(filtered, np.array([[0.7], [0.9]]), 0.6)[:, 0]
    np.testing.assert_allclose(got, [0.55, 0.2, 0.25])


def test_thresholds_hold_the_previous_intent() -> None:
    ensemble = np.array(
        [[0.2, 0.1, 0.6, 0.3, 0.2], [0.7, 0.45, 0.2, 0.3, 0.1], [0.1, 0.45, 0.2, 0.4, 0.7]]
    )
    got = threshold_intents(ensemble, (0.5, 0.5, 0.65), previous=Intent.RELAX)
    # tick 0 open (0.7 > 0.5); tick 1 tie open/close at 0.45: argmax takes open, below L^O,
    # hold; tick 2 relax (0.6); tick 3 close 0.4 < 0.65, hold relax; tick 4 close 0.7.
    assert got.tolist() == [1, 1, 0, 0, 2]


@pytest.mark.parametrize(
    ("intent", "previous", "expected"),
    [
        (Intent.OPEN, MotorCommand.EXTEND_TENDON, MotorCommand.RETRACT_TENDON),
        (Intent.CLOSE, MotorCommand.RETRACT_TENDON, MotorCommand.EXTEND_TENDON),
        (Intent.RELAX, MotorCommand.RETRACT_TENDON, MotorCommand.RETRACT_TENDON),
        (Intent.RELAX, MotorCommand.EXTEND_TENDON, MotorCommand.EXTEND_TENDON),
    ],
)
def test_motor_command_rule(intent: Intent, previous: MotorCommand, expected: MotorCommand) -> None:
    assert next_motor_command(intent, previous) == expected


def test_motor_commands_vectorised_starts_extended() -> None:
    got = motor_commands(np.array([0, 0, 1, 0, 2, 0, 1]))
    assert got.tolist() == [0, 0, 1, 1, 0, 0, 1]


def test_oracle_labels_only_when_confident_learners_agree() -> None:
    filtered = np.array(
        [
            [[0.98, 0.98], [0.01, 0.01], [0.01, 0.01]],  # confident relax at both ticks
            [[0.4, 0.01], [0.3, 0.01], [0.3, 0.98]],  # unconfident, then confident close
            [[0.97, 0.3], [0.02, 0.3], [0.01, 0.4]],  # confident relax, then unconfident
        ]
    )
    agreed, unconfident = oracle_labels(filtered, entropy(filtered), 0.2, 0.8)
    assert agreed[0] == Intent.RELAX  # learners 0 and 2 agree
    assert unconfident[:, 0].tolist() == [False, True, False]
    assert agreed[1] == NO_LABEL  # confident learners 0 (relax) and 1 (close) disagree
    assert unconfident[:, 1].tolist() == [False, False, True]
    one_confident = filtered[1:2]  # learner 1 alone: no confident learner, then close
    agreed, _ = oracle_labels(one_confident, entropy(one_confident), 0.2, 0.8)
    assert agreed.tolist() == [NO_LABEL, Intent.CLOSE]


def test_a_small_stream_by_hand() -> None:
    """One learner on one feature; x jumps from open-like to close-like at tick 30.

    The 26-sample median flips once 14 of 26 samples are new: at tick 43 (tick 42 is the
    13/13 tie, whose median is the mean of one old and one new value, 0.5, not > 0.5).
    """
    features = np.array([[-0.5], [0.5], [-1.5], [-0.5], [0.5], [1.5]])
    ensemble = fit_ensemble(features, np.array([0, 0, 1, 1, 2, 2]), [(0,)])
    stream = np.concatenate([np.full(30, -3.0), np.full(40, 3.0)])[:, None]
    config = AlgorithmConfig(adapt=False)
    expected_intents = [Intent.OPEN] * 43 + [Intent.CLOSE] * 27
    expected_commands = [MotorCommand.RETRACT_TENDON] * 43 + [MotorCommand.EXTEND_TENDON] * 27
    batch = run_stream(ensemble, config, stream)
    assert batch.intents.tolist() == expected_intents
    assert batch.commands.tolist() == expected_commands
    per_sample = DeviceStream(ensemble, config)
    outputs = [per_sample.step(row) for row in stream]
    assert [o.intent for o in outputs] == expected_intents
    assert outputs[42].ensemble[2] == pytest.approx(0.5, abs=1e-4)  # (≈0 + ≈1) / 2
