"""The model ``orthosis up`` runs: the one given with ``--model``, or one trained from a
simulated abbreviated calibration (the paper's protocol, simulated subject) with DSSM-partial."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from orthosis.algorithm.methods import train
from orthosis.model.model_file import Method, Model, load_model, save_model

logger = logging.getLogger(__name__)

DEFAULT_METHOD: Method = "dssm-partial"


@dataclass(frozen=True)
class ProvidedModel:
    path: Path
    version: int
    method: str
    origin: str  # how it came to be, for the operator


def given_model(path: Path) -> ProvidedModel:
    """Validate ``path`` before any service sees it (raises ``ModelFormatError``)."""
    model = load_model(path)
    return ProvidedModel(path.resolve(), model.version, model.document.method, "given")


def train_default_model(models_dir: Path, seed: int) -> ProvidedModel:
    """Simulate the abbreviated calibration of ``seed``, train DSSM-partial on it and save it
    as ``models_dir/default-seed<seed>.json``. Retrained on every start: it is deterministic
    in the seed and the software, so a cached file could only ever be stale."""
    # Imported here: only needed without --model.
    from orthosis.sim.simulated_subject import calibration_recording  # noqa: PLC0415

    started = time.monotonic()
    recording = calibration_recording(seed)
    model: Model = train(DEFAULT_METHOD, recording, seed=seed)
    path = models_dir / f"default-seed{seed}.json"
    save_model(model, path)
    logger.info(
        "trained %s on the simulated calibration %r (%d ticks, seed %d) in %.1f s: %s",
        DEFAULT_METHOD, recording.name, recording.n_ticks, seed,
        time.monotonic() - started, path,
    )  # fmt: skip
    origin = f"trained on a simulated abbreviated calibration, seed {seed}"
    return ProvidedModel(path, model.version, DEFAULT_METHOD, origin)
