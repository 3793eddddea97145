"""Every Zenoh key expression of the system, in one place.

The core builds key strings only; it never touches Zenoh. Layout:
``orthosis/<device>/sensors/<modality>``, ``.../features``, ``.../learners``, ``.../intent``,
``.../motor/command``, ``.../motor/state``, ``.../label``, ``.../model``, ``.../config``,
``.../override`` (the device's emergency button), ``.../override/therapist`` (the therapists'
override, from the control plane), ``.../events``, ``.../ack`` (acknowledgements of config
and model), ``.../oracle/status``; presence as liveliness tokens under
``orthosis/<device>/alive/``.
"""

from __future__ import annotations

import re
from enum import StrEnum

from orthosis.errors import InvalidInputError

ROOT = "orthosis"
_DEVICE_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class Modality(StrEnum):
    EMG = "emg"
    IMU = "imu"
    PRESSURE = "pressure"
    MOTOR = "motor"


def check_device_id(device: str) -> str:
    """Device ids are path-safe tokens: no '/', '*', '$' or '?' can reach a key expression."""
    if not _DEVICE_ID.match(device):
        raise InvalidInputError(
            f"device id {device!r} is invalid: use 1-64 characters of A-Z a-z 0-9 _ -"
        )
    return device


def device_root(device: str) -> str:
    return f"{ROOT}/{check_device_id(device)}"


def sensor(device: str, modality: Modality) -> str:
    return f"{device_root(device)}/sensors/{modality.value}"


def sensors(device: str) -> str:
    return f"{device_root(device)}/sensors/*"


def features(device: str) -> str:
    return f"{device_root(device)}/features"


def learners(device: str) -> str:
    return f"{device_root(device)}/learners"


def intent(device: str) -> str:
    return f"{device_root(device)}/intent"


def motor_command(device: str) -> str:
    return f"{device_root(device)}/motor/command"


def motor_state(device: str) -> str:
    return f"{device_root(device)}/motor/state"


def label(device: str) -> str:
    return f"{device_root(device)}/label"


def model(device: str) -> str:
    return f"{device_root(device)}/model"


def oracle_status(device: str) -> str:
    return f"{device_root(device)}/oracle/status"


def config(device: str) -> str:
    return f"{device_root(device)}/config"


def override(device: str) -> str:
    """The device's own emergency button (the gateway publishes it from the device)."""
    return f"{device_root(device)}/override"


def therapist_override(device: str) -> str:
    """The therapists' override (the control plane's page): a key of its own, so that the
    motor bridge knows each origin's state and a release of one never cancels the other."""
    return f"{device_root(device)}/override/therapist"


def events(device: str) -> str:
    return f"{device_root(device)}/events"


def acknowledgement(device: str) -> str:
    return f"{device_root(device)}/ack"


def alive(device: str, service: str) -> str:
    """Liveliness token of one service instance serving one device."""
    return f"{device_root(device)}/alive/{service}"


def everything(device: str) -> str:
    return f"{device_root(device)}/**"


# Batches of a stream between the pipeline's services (``orthosis.wire.tick_batches``).
# ``@batch`` is a verbatim chunk: only a key expression naming it matches it, so a monitor's
# ``orthosis/**`` sees the per-device messages, never their batches.
BATCH_CHUNK = "@batch"


def batch(stream: str, publisher: str) -> str:
    """Where ``publisher`` (a service) puts its batches of ``stream`` (e.g. "features")."""
    return f"{ROOT}/{BATCH_CHUNK}/{stream}/{publisher}"


def batches(stream: str) -> str:
    """Every publisher's batches of ``stream``."""
    return f"{ROOT}/{BATCH_CHUNK}/{stream}/*"


ALL_DEVICES = f"{ROOT}/*"
ALL_ALIVE = f"{ROOT}/*/alive/*"
ALL_ACKNOWLEDGEMENTS = f"{ROOT}/*/ack"


def device_of(key: str) -> str:
    """The device id of a concrete key ``orthosis/<device>/...``."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise InvalidInputError(f"key {key!r} is not under {ROOT}/<device>/")
    return check_device_id(parts[1])


# Calibration: the control plane's protocol runner publishes each cue for the
# subject (the page shows it, a simulated subject follows it) and the protocol's motor
# commands, which the motor bridge obeys only while a calibration is active.
def cue(device: str) -> str:
    return f"{device_root(device)}/calibration/cue"


def calibration_motor(device: str) -> str:
    return f"{device_root(device)}/calibration/motor"


# Simulation only: what the simulated subject really intends, published by the device
# emulator so that a monitor can score live accuracy and the recorder keeps it. Never an
# input of the pipeline (a real subject has no such topic).
def simulation_truth(device: str) -> str:
    return f"{device_root(device)}/simulation/true_intent"


def simulation_button(device: str) -> str:
    """Simulation only: presses the emulated device's physical emergency button (a test or
    a demo's hand on the device); the device then reports it like any button press."""
    return f"{device_root(device)}/simulation/button"
