"""The oracle / updater of one device: its current model, config and ``OracleState``, the
announcement of every new model version and one ``OracleStatus`` per processed tick. All of
it runs in the service's worker thread."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from orthosis.algorithm.algorithm_config import OracleSettings
from orthosis.algorithm.armband_alignment import ArmbandAligner, Realignment
from orthosis.algorithm.class_tracking import ClassTracker, MeanUpdate, shift_learner_means
from orthosis.algorithm.ensemble import Ensemble
from orthosis.algorithm.streaming import OracleState
from orthosis.model.model_file import Model, tracking_document
from orthosis.model.model_lineage import ModelSwitch, announcement_of
from orthosis.wire import keys
from orthosis.wire.messages import DeviceConfig, LearnerOutputs, ModelAnnouncement, OracleStatus
from orthosis_services.bus import InputRejectedError, Precedence, Received
from orthosis_services.bus.device_runner import DeviceContext
from orthosis_services.bus.model_follower import Origin
from orthosis_services.bus.publisher import Delivery, TypedPublisher
from orthosis_services.bus.served_model import ModelDevice, is_newer_config

SERVICE = "oracle"
KEPT_CONFIGS = 8  # inference is at most a few ticks behind a config change, never 8 changes


@dataclass(frozen=True)
class TickChanges:
    """What one tick changed: an oracle update of the learners, an armband re-alignment, a
    class-mean update (each None when it did not happen). Any of them is a new model."""

    updated: Ensemble | None
    realignment: Realignment | None
    mean_update: MeanUpdate | None

    @property
    def any(self) -> bool:
        return not (self.updated is None and self.realignment is None and self.mean_update is None)


class DeviceOracle(ModelDevice):
    """Everything of one device. ``on_learners`` does one tick's work."""

    def __init__(
        self, context: DeviceContext, device: str, model: Model, *, query_config: bool
    ) -> None:
        session, inbox = context.session, context.inbox
        # Configs by version: a tick is labelled with the oracle settings of the config its
        # learner outputs name, so that config changes apply at the same tick as in inference.
        self.configs: dict[int, DeviceConfig] = {}
        self.state = OracleState(model.ensemble.size, oracle_updates=model.document.oracle_updates)
        # aligned-dssm: the armband re-alignment detector runs here, in lockstep with the
        # oracle, on the features as inference turned them; a re-alignment is a new model.
        self.aligner: ArmbandAligner | None = model.new_aligner()
        # tracking-dssm: the class-mean tracker runs here too, on the same features, after
        # the aligner (as in ``DeviceStream.step``); a mean update is a new model, and the
        # model document carries the tracker's state, so a snapshot restores it.
        self.tracker: ClassTracker | None = model.new_tracker()
        self._behind_reported: int | None = None
        self._statuses = context.stream_publisher(keys.oracle_status(device), OracleStatus)
        self._announcements = TypedPublisher(
            session, keys.model(device), ModelAnnouncement, Delivery.STATE
        )
        super().__init__(context, device, model)
        configs = inbox.subscribe(
            keys.config(device), DeviceConfig, self.on_config, precedence=Precedence.URGENT
        )
        inbox.subscribe(keys.learners(device), LearnerOutputs, self.on_learners)
        if query_config:
            context.query_config(device, configs)

    @property
    def config_version(self) -> int:
        return max(self.configs, default=0)

    def oracle_settings(self, config_version: int) -> OracleSettings:
        """The oracle settings of ``config_version`` (0: the model's own). A version not
        received (yet) falls back to the newest received before it."""
        known = [version for version in self.configs if version <= config_version]
        if not known:
            return self.model.document.algorithm.oracle
        return self.configs[max(known)].oracle

    def close(self) -> None:
        super().close()
        self._statuses.close()
        self._announcements.close()

    def loaded_note(self) -> str:
        return "" if self.adapt else " (static: no updates)"

    def on_learners(self, received: Received[LearnerOutputs]) -> None:
        message = received.message
        features, filtered, entropies = self._arrays(message)
        if message.model_version > self.model.version:
            self._behind(message)
        elif self.adapt:
            settings = self.oracle_settings(message.config_version)
            updated = self.state.observe(
                self.model.ensemble, features, filtered, entropies, settings
            )
            changes = TickChanges(
                updated=updated,
                realignment=None if self.aligner is None else self.aligner.observe(features),
                mean_update=None if self.tracker is None else self.tracker.observe(features),
            )
            if changes.any:
                self._announce(changes, message)
        # After the announcement: inference waits for this status, then for its model version.
        self._statuses.put(
            OracleStatus(
                device=self.device,
                seq=message.seq,
                sensor_time_ns=message.sensor_time_ns,
                model_version=self.model.version,
                pooled_samples=self.state.pooled,
                oracle_updates=self.state.oracle_updates,
            )
        )

    def on_model(self, received: Received[ModelAnnouncement], _origin: Origin) -> None:
        """A newer model announced by someone else (or fetched because we fell behind)."""
        switch = self.take(received.message)
        if switch is None:
            return  # our own announcement coming back, or an older model
        model, recalibrated = switch.model, switch.recalibration
        self.events.event(
            "model_adopted",
            "info",
            f"following model version {model.version} announced on {keys.model(self.device)}"
            + ("; a recalibration: the pool starts afresh" if recalibrated else ""),
            model_version=model.version,
            oracle_updates=model.document.oracle_updates,
            recalibration=recalibrated,
        )

    def switched(self, switch: ModelSwitch) -> None:
        """Adopt a newer model of the same lineage, or restart with a recalibration: samples
        pooled on the old standardisation mean nothing to the new ensemble."""
        model = switch.model
        if switch.recalibration:
            updates = model.document.oracle_updates
            self.state = OracleState(model.ensemble.size, oracle_updates=updates)
            self.aligner = model.new_aligner()  # the new calibration's activation model
        else:
            # The same lineage: the buffers stay (same standardised features, labels agreed
            # by the ensemble).
            self.state.oracle_updates = model.document.oracle_updates
            if self.aligner is not None:
                self.aligner.shift = model.alignment_shift
        # Either way the tracker is the adopted model's: fresh for a recalibration, and for
        # the same lineage (e.g. a restored snapshot) the tracked state the learners carry.
        self.tracker = model.new_tracker()

    def on_config(self, received: Received[DeviceConfig]) -> None:
        config = received.message
        if not is_newer_config(config, self.config_version):
            return
        self.configs[config.config_version] = config
        for old in sorted(self.configs)[:-KEPT_CONFIGS]:
            del self.configs[old]
        self.events.event(
            "config_applied",
            "info",
            f"config version {config.config_version} in force from the first tick inference "
            "runs with it",
            config_version=config.config_version,
            oracle=config.oracle.model_dump(),
        )

    def _arrays(self, message: LearnerOutputs) -> tuple[np.ndarray[Any, np.dtype[np.float64]], ...]:
        """The message's vectors as arrays, after checking their lengths against the model."""
        eta, d = self.model.ensemble.size, len(self.model.feature_names)
        lengths = {
            "features": (len(message.features), d),
            "filtered_probabilities": (len(message.filtered_probabilities), eta),
            "entropies": (len(message.entropies), eta),
        }
        for name, (got, expected) in lengths.items():
            if got != expected:
                raise InputRejectedError(
                    "wrong_length",
                    f"seq {message.seq}: {name} has {got} entries, the model of version "
                    f"{self.model.version} needs {expected}",
                )
        return (
            np.asarray(message.features, dtype=np.float64),
            np.asarray(message.filtered_probabilities, dtype=np.float64),
            np.asarray(message.entropies, dtype=np.float64),
        )

    def _announce(self, changes: TickChanges, message: LearnerOutputs) -> None:
        """Announce the model after this tick's changes, in force from the next tick, and
        tell of each change."""
        model = self._next_model(changes)
        announcement = announcement_of(
            model, self.device, tick=message.seq, sensor_time_ns=message.sensor_time_ns
        )
        previous = self.model.ensemble
        self._announcements.put(announcement)
        self.serve(model, announcement)
        if changes.realignment is not None:
            self._realigned(changes.realignment, model, message)
        if changes.mean_update is not None:
            self._means_tracked(changes.mean_update, model, message)
        if changes.updated is not None:
            self._learners_updated(changes.updated, previous, model, message)

    def _next_model(self, changes: TickChanges) -> Model:
        """The next model version: the oracle-updated (or current) ensemble, its class means
        moved by the mean update's change — the order ``DeviceStream.step`` applies them."""
        ensemble = self.model.ensemble if changes.updated is None else changes.updated
        if changes.mean_update is not None and self.tracker is not None:
            ensemble = shift_learner_means(
                ensemble, changes.mean_update.change, self.tracker.model.emg_columns
            )
        document = self.model.document.alignment
        realignment = changes.realignment
        return self.model.with_update(
            ensemble,
            oracle_updates=self.state.oracle_updates,
            shift=self.model.alignment_shift if realignment is None else realignment.shift,
            realignments=(0 if document is None else document.realignments)
            + (realignment is not None),
            tracking=None if self.tracker is None else tracking_document(self.tracker),
        )

    def _realigned(self, realignment: Realignment, model: Model, message: LearnerOutputs) -> None:
        self.events.event(
            "armband_realigned",
            "info",
            f"armband turned back by {realignment.shift} electrode(s) (was "
            f"{realignment.previous_shift}) from tick {message.seq + 1}, model version "
            f"{model.version}: {realignment.evidence_nats:.0f} nats of evidence",
            model_version=model.version,
            tick=message.seq,
            previous_shift=realignment.previous_shift,
            shift=realignment.shift,
            shift_degrees=realignment.shift * 45.0,
            evidence_nats=realignment.evidence_nats,
            sensor_time_ns=message.sensor_time_ns,
        )

    def _means_tracked(self, update: MeanUpdate, model: Model, message: LearnerOutputs) -> None:
        # Offsets are in standardised units: one unit is one standard deviation of that
        # electrode over the calibration, which a therapist knows as "the calibration's spread".
        largest = float(np.max(np.abs(update.offset)))
        if update.engaged:
            what = (
                f"class means follow the session (largest move {largest:.2f} calibration spreads)"
            )
        else:
            what = "back to the calibration's class means (they fit the session again)"
        self.events.event(
            "class_means_tracked",
            "info",
            f"{what} from tick {message.seq + 1}, model version {model.version}",
            model_version=model.version,
            tick=message.seq,
            engaged=update.engaged,
            fit_gain_nats=update.fit_gain_nats,
            largest_offset_sd=largest,
            sensor_time_ns=message.sensor_time_ns,
        )

    def _learners_updated(
        self, updated: Ensemble, previous: Ensemble, model: Model, message: LearnerOutputs
    ) -> None:
        samples = [
            int(new.class_counts.sum() - old.class_counts.sum())
            for new, old in zip(updated.learners, previous.learners, strict=True)
        ]
        self.events.event(
            "model_updated",
            "info",
            f"model version {model.version} after tick {message.seq}: "
            f"{sum(samples)} oracle-labelled sample(s) over {len(samples)} learner(s)",
            model_version=model.version,
            oracle_updates=self.state.oracle_updates,
            tick=message.seq,
            samples_per_learner=samples,
            sensor_time_ns=message.sensor_time_ns,
        )

    def _behind(self, message: LearnerOutputs) -> None:
        """Inference runs a newer model than ours: ask for it instead of updating an old one
        (which would announce a version that already exists)."""
        self.follower.query(attempts=3)
        if self._behind_reported != message.model_version:
            self._behind_reported = message.model_version
            self.events.event(
                "model_behind",
                "warning",
                f"inference runs model version {message.model_version}, the oracle "
                f"{self.model.version}: fetching it; ticks are not labelled meanwhile",
                model_version=self.model.version,
                inference_model_version=message.model_version,
            )
