"""Everything the standardiser holds for one device: the active model, the
sensor-time order, the feature assembler and the checks on the device's sensor clock — pure
of Zenoh, so the service only moves messages in and out.

Clock rules (per device), checked before anything changes: a sample earlier than its topic's
last one (EMG: not later) is rejected as ``time_went_backwards``, one more than
``max_time_jump_ns`` ahead of the device's newest as ``time_jump`` (rather than emitting
thousands of ticks). A restarted or re-clocked source is told from a stray sample by
``restart_run`` consecutive off-timeline EMG samples that keep time among themselves, or by
``resync_after_ns`` of silence before it: then a new timeline starts — the assembler starts
afresh and tick indices follow the new clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from orthosis.errors import InvalidInputError
from orthosis.features.feature_assembler import FeatureAssembler
from orthosis.features.feature_stage import EmgKind, FeatureSpec
from orthosis.model.model_file import Model
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    EmgSample,
    FeatureVector,
    JointAngleSample,
    MotorPositionSample,
    PressureSample,
    SensorMessage,
)
from orthosis_services.bus import InputRejectedError
from orthosis_services.bus.notice import Notice
from orthosis_services.standardiser.sensor_time_order import SensorTimeOrder

EmgKindSetting = Literal["auto", "raw", "envelope"]

# Feature name of each non-EMG modality, and the FeatureSpec flag that turns it on.
_HELD: dict[Modality, tuple[str, str]] = {
    Modality.MOTOR: ("motor", "motor"),
    Modality.IMU: ("d_joint", "joint_angle"),
    Modality.PRESSURE: ("d_pressure", "pressure"),
}


@dataclass(frozen=True)
class Rejection:
    topic: str
    reason: str
    text: str
    sensor_time_ns: int | None


@dataclass
class Outcome:
    """What handling one message produced, for the service to publish and report."""

    features: list[FeatureVector] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)
    notices: list[Notice] = field(default_factory=list)


def modalities_of(feature_names: tuple[str, ...]) -> tuple[Modality, ...]:
    """The sensor topics a model's features need: EMG always (it drives the ticks)."""
    held = tuple(m for m, (name, _) in _HELD.items() if name in feature_names)
    return (Modality.EMG, *held)


class DeviceFeatures:
    """One device's path from sensor samples to standardised feature vectors."""

    def __init__(
        self,
        device: str,
        model: Model,
        *,
        emg_kind: EmgKindSetting = "auto",
        envelope_window_samples: int = 40,
        max_time_jump_ns: int = 10_000_000_000,
        lateness_ns: int = 100_000_000,
        restart_run: int = 5,
        resync_after_ns: int = 1_000_000_000,
    ) -> None:
        self.device = device
        self.model = model
        self.modalities = modalities_of(model.feature_names)
        self._emg_kind_setting: EmgKindSetting = emg_kind
        self._window = envelope_window_samples
        self._max_jump_ns = max_time_jump_ns
        self._lateness_ns = lateness_ns
        self._restart_run = restart_run
        self._resync_after_ns = resync_after_ns
        self.ticks_published = 0
        self._reset()

    def _reset(self) -> None:
        self._emg_kind: EmgKind | None = (
            None if self._emg_kind_setting == "auto" else self._emg_kind_setting
        )
        self._assembler: FeatureAssembler | None = None
        self._columns: list[int] = []
        self._time_order: SensorTimeOrder[SensorMessage] = SensorTimeOrder(
            [m.value for m in self.modalities], self._lateness_ns
        )
        self._last_ns: dict[Modality, int] = {}
        self._newest_ns: int | None = None
        self._jump_run: list[int] = []
        self._last_received_ns: int | None = None

    @property
    def model_version(self) -> int:
        return self.model.version

    def check_features(self, model: Model) -> None:
        """``InputRejectedError`` (``feature_mismatch``) unless ``model`` has the running
        model's features: the only ones this device's streams are assembled into."""
        if model.feature_names != self.model.feature_names:
            raise InputRejectedError(
                "feature_mismatch",
                f"model {model.version} has features {list(model.feature_names)}, the running "
                f"model {list(self.model.feature_names)}",
            )

    def adopt(self, model: Model) -> Notice:
        """Switch to ``model`` between ticks; it must have the same features (an oracle update
        or a recalibration keeps them). Raises ``InputRejectedError`` otherwise."""
        self.check_features(model)
        old = self.model.standardiser
        changed = not (
            np.array_equal(old.mean, model.standardiser.mean)
            and np.array_equal(old.scale, model.standardiser.scale)
        )
        previous, self.model = self.model.version, model
        return Notice(
            "model_adopted",
            "info",
            f"model {model.version} adopted after {previous}"
            + ("; standardisation statistics changed" if changed else ""),
            {"model_version": model.version, "statistics_changed": changed},
        )

    def sample(self, modality: Modality, message: SensorMessage, received_ns: int) -> Outcome:
        """Take one validated sensor message of the device, which arrived at ``received_ns``
        (monotonic). Raises ``InputRejectedError`` when it cannot be used, having changed
        nothing; otherwise returns the ticks it completed."""
        outcome = Outcome()
        time_ns = message.sensor_time_ns
        if isinstance(message, EmgSample):
            self._check_emg_kind(message)
        problem = self._off_timeline(modality, time_ns)
        if problem is not None:
            silent = (
                self._last_received_ns is not None
                and received_ns - self._last_received_ns > self._resync_after_ns
            )
            if not silent and not self._starts_timeline(modality, time_ns):
                raise InputRejectedError(*problem)
            outcome.notices.append(self._restart(problem[1]))
            if isinstance(message, EmgSample):
                self._check_emg_kind(message)
        if isinstance(message, EmgSample):
            self._jump_run.clear()
            if self._emg_kind is None:
                self._emg_kind = message.kind
        self._last_ns[modality] = time_ns
        self._newest_ns = time_ns if self._newest_ns is None else max(self._newest_ns, time_ns)
        self._last_received_ns = received_ns
        stalled_before = self._time_order.stalled
        for released in self._time_order.add(modality.value, time_ns, message, received_ns):
            self._push(Modality(released.modality), released.item, outcome)
        self._report_stalls(stalled_before, outcome)
        return outcome

    def _check_emg_kind(self, message: EmgSample) -> None:
        if self._emg_kind is not None and message.kind != self._emg_kind:
            raise InputRejectedError(
                "wrong_emg_kind",
                f"emg kind {message.kind!r}, this device streams {self._emg_kind!r}",
            )

    def _off_timeline(self, modality: Modality, time_ns: int) -> tuple[str, str] | None:
        """(reason, text) if the sample does not continue the device's sensor clock."""
        last = self._last_ns.get(modality)
        if last is not None and (time_ns < last or (time_ns == last and modality == Modality.EMG)):
            return (
                "time_went_backwards",
                f"{modality.value} sensor_time_ns {time_ns} does not advance past {last}",
            )
        if self._newest_ns is not None and time_ns - self._newest_ns > self._max_jump_ns:
            return (
                "time_jump",
                f"{modality.value} sensor_time_ns {time_ns} is "
                f"{(time_ns - self._newest_ns) / 1e9:.3f} s ahead of the device's newest "
                f"sample (limit {self._max_jump_ns / 1e9:g} s)",
            )
        return None

    def _starts_timeline(self, modality: Modality, time_ns: int) -> bool:
        """Whether this off-timeline EMG sample completes a run of ``restart_run`` that keep
        time among themselves: a restarted or re-clocked source, not a stray sample."""
        if modality != Modality.EMG:
            return False
        run = self._jump_run
        if run and not 0 < time_ns - run[-1] <= self._max_jump_ns:
            run.clear()
        run.append(time_ns)
        return len(run) >= self._restart_run

    def _restart(self, why: str) -> Notice:
        self._reset()
        return Notice("stream_restarted", "warning", f"new sensor timeline: {why}", {})

    def _assembler_for_push(self) -> FeatureAssembler:
        if self._assembler is None:
            assert self._emg_kind is not None  # the time order releases nothing before EMG
            flags = {flag: name in self.model.feature_names for name, flag in _HELD.values()}
            spec = FeatureSpec(
                emg_kind=self._emg_kind, envelope_window_samples=self._window, **flags
            )
            self._columns = [spec.feature_names.index(n) for n in self.model.feature_names]
            self._assembler = FeatureAssembler(spec)
        return self._assembler

    def _push(self, modality: Modality, message: SensorMessage, outcome: Outcome) -> None:
        assembler = self._assembler_for_push()
        time_ns = message.sensor_time_ns
        try:
            if isinstance(message, EmgSample):
                ticks = assembler.push_emg(time_ns, message.emg)
            else:
                if isinstance(message, MotorPositionSample):
                    assembler.push_motor(time_ns, message.motor_position_counts)
                elif isinstance(message, JointAngleSample):
                    assembler.push_joint_angle(time_ns, message.joint_angle_rad)
                elif isinstance(message, PressureSample):
                    assembler.push_pressure(time_ns, message.pressure_n)
                return
        except InvalidInputError as error:
            reason = "time_went_backwards" if "time" in str(error) else "invalid_value"
            outcome.rejections.append(
                Rejection(f"sensors/{modality.value}", reason, str(error), time_ns)
            )
            return
        model = self.model
        for tick in ticks:
            features = model.standardiser.transform(tick.features[self._columns])
            outcome.features.append(
                FeatureVector(
                    device=self.device,
                    seq=tick.tick_index,
                    sensor_time_ns=tick.tick_time_ns,
                    feature_names=list(model.feature_names),
                    features=features.tolist(),
                    model_version=model.version,
                )
            )
        self.ticks_published += len(ticks)

    def _report_stalls(self, before: frozenset[str], outcome: Outcome) -> None:
        after = self._time_order.stalled
        for name in sorted(after - before):
            outcome.notices.append(
                Notice(
                    "modality_stalled",
                    "warning",
                    f"{name} is silent and more than {self._lateness_ns / 1e6:g} ms of sensor "
                    "time behind: features go on with its last value",
                    {"modality": name},
                )
            )
        for name in sorted(before - after):
            outcome.notices.append(
                Notice("modality_resumed", "info", f"{name} caught up", {"modality": name})
            )
