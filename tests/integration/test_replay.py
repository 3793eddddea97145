"""Live = offline through recordings: a lab session imported into MCAP is replayed in lockstep
(a window of ticks in flight) through all five pipeline services while the recorder records
the device; the recorded motor commands equal, tick for tick, those the offline evaluator
computes from the same MCAP file, and so does the motor-command accuracy."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orthosis.model.model_file import save_model
from orthosis.studies.evaluation import evaluate_model, run_model
from orthosis.wire import keys
from orthosis.wire.messages import MotorCommandMessage
from orthosis_services.recordings.dataset_import import import_source
from orthosis_services.recordings.mcap_reader import read_mcap
from orthosis_services.recordings.mcap_recording import load_mcap_recording
from orthosis_services.recordings.recording_info import summarise
from tests.integration.conftest import Collect, StartService
from tests.mcap_doctor import assert_doctor_passes
from tests.real_data import adaptive_lab_model, lab_csv

DEVICE = "lab1"
REPLAYED_AS = "replay7"  # device remapping: the replay runs beside a live lab1
SECONDS = 25


@pytest.mark.data
def test_lockstep_replay_of_a_recording_equals_the_offline_evaluation(
    tmp_path: Path,
    router_endpoint: str,
    start_service: StartService,
    collect: Collect,
) -> None:
    source = lab_csv("jx_00.csv")
    model = adaptive_lab_model()
    model_path = tmp_path / "model.json"
    save_model(model, model_path)
    imported = import_source(
        f"{source}#seconds=0-{SECONDS}", tmp_path / "jx_00.mcap", device=DEVICE
    ).path
    offline_recording = load_mcap_recording(imported)
    offline = run_model(model, offline_recording)
    ticks = offline_recording.n_ticks
    assert offline.oracle_updates >= 2, "the replayed stretch must exercise the oracle"

    commands = collect(keys.motor_command(REPLAYED_AS), MotorCommandMessage)
    device = ["--device", REPLAYED_AS]
    model_flag = ["--model", str(model_path)]
    recorded = tmp_path / "session.mcap"
    recorder = start_service(
        "recorder", "recorder", [REPLAYED_AS], *device, "--output", str(recorded)
    )
    # The bridge's wall-clock rules (an intent waiting 100 ms is stale) would turn a starved
    # process on a busy test machine into missing commands: a replay's watchdog is looser.
    start_service(
        "motor_bridge", "motor_bridge", [REPLAYED_AS], *device, "--model-version", "0",
        "--watchdog-timeout-ms", "1000",
    )  # fmt: skip
    start_service("oracle", "oracle", [REPLAYED_AS], *device, *model_flag)
    start_service("inference", "inference", [REPLAYED_AS], *device, *model_flag, "--lockstep")
    standardiser = start_service(
        "standardiser", "standardiser", [REPLAYED_AS], *device, *model_flag
    )

    started = time.monotonic()
    replay = subprocess.run(
        [
            sys.executable, "-m", "orthosis_services.replay", str(imported),
            "--map", f"{DEVICE}={REPLAYED_AS}", "--pacing", "lockstep",
            "--lockstep-window", "8", "--connect", router_endpoint, "--no-progress",
        ],
        capture_output=True, text=True, timeout=240, check=False,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    commands.expect(
        lambda m: m.seq == ticks - 1 and m.source == "classifier",
        what=f"the classifier command of tick {ticks - 1}",
        timeout_s=60.0,
    )
    elapsed = time.monotonic() - started
    assert standardiser.stop() == 0  # nothing more to record: stop the path, then the recorder
    assert recorder.stop() == 0

    contents = read_mcap(recorded)
    live: dict[int, int] = {}
    for message in contents.messages:
        if message.topic == "motor/command":
            command = message.decoded()
            assert isinstance(command, MotorCommandMessage)
            if command.source == "classifier":
                live.setdefault(command.seq, int(command.command))
    assert sorted(live) == list(range(ticks)), "the recorder missed motor commands"
    live_commands = np.array([live[t] for t in range(ticks)], dtype=np.int8)
    mismatches = np.flatnonzero(live_commands != offline.commands)
    assert mismatches.size == 0, f"live and offline differ at ticks {mismatches[:20].tolist()}"

    # The accuracy `orthosis recording info` reports for the session equals `evaluate`'s.
    (row,) = evaluate_model(model, [offline_recording])
    (accuracy,) = summarise(contents).accuracy
    assert accuracy.device == REPLAYED_AS
    assert accuracy.motor_command_accuracy == row.motor_command_accuracy
    assert_doctor_passes(recorded)
    print(json.dumps({"ticks": ticks, "seconds": elapsed, "x_real_time": SECONDS / elapsed}))
