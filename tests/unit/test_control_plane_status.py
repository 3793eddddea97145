"""The control plane's view of a device from bus messages (pure: an injected clock), and what
``orthosis up`` gives the control plane on its command line."""

from __future__ import annotations

from pathlib import Path
from typing import get_args

from orthosis.intents import Intent, MotorCommand
from orthosis.wire.messages import Event, IntentMessage, MotorCommandMessage
from orthosis_services.control_plane.device_status import DeviceStatusBoard
from orthosis_services.launcher.control_plane_access import prepare_access
from orthosis_services.launcher.service_plan import PlanInputs, plan

MS = 1_000_000


def intent(seq: int, config_version: int = 0) -> IntentMessage:
    return IntentMessage(
        device="d1", seq=seq, sensor_time_ns=seq * 10 * MS, intent=Intent.OPEN,
        ensemble_probabilities=[0.1, 0.8, 0.1], model_version=2, config_version=config_version,
        oracle_updates=2,
    )  # fmt: skip


def test_rates_count_the_recent_window_only() -> None:
    now = [0]
    board = DeviceStatusBoard(1.0, clock_ns=lambda: now[0])
    for tick in range(100):  # 100 Hz for one second
        now[0] = tick * 10 * MS
        board.arrived("d1", "intent")
    assert board.status("d1", 0).rates_hz == {"intent": 100.0}
    now[0] += 1_500 * MS  # silence: the old arrivals leave the window
    assert board.status("d1", 0).rates_hz == {"intent": 0.0}


def test_status_names_intent_command_watchdog_and_the_last_warning() -> None:
    board = DeviceStatusBoard(1.0)
    empty = board.status("d1", 0)
    assert (empty.online, empty.intent, empty.watchdog) == (False, None, "unknown")
    board.presence("d1", "inference", alive=True)
    board.intent(intent(5, config_version=3))
    board.motor_command(
        MotorCommandMessage(
            device="d1", seq=5, sensor_time_ns=50 * MS, command=MotorCommand.RETRACT_TENDON,
            source="watchdog",
        )
    )  # fmt: skip
    board.event(
        Event(device="d1", service="motor_bridge", kind="watchdog_hold", severity="warning",
              text="holding: no intent", wall_time_ns=1)
    )  # fmt: skip
    status = board.status("d1", 4)
    assert status.online is True
    assert status.services == ["inference"]
    assert (status.intent, status.motor_command, status.watchdog) == (
        "open", "retract_tendon", "holding",
    )  # fmt: skip
    assert (status.model_version, status.oracle_updates) == (2, 2)
    assert (status.config_version, status.applied_version) == (4, 3)
    assert status.last_error == "motor_bridge: watchdog_hold: holding: no intent"
    board.presence("d1", "inference", alive=False)
    assert board.status("d1", 4).online is False


def test_up_gives_the_control_plane_a_private_token_and_a_kept_database(tmp_path: Path) -> None:
    access = prepare_access(tmp_path, 18_000)
    assert (access.tokens_file.stat().st_mode & 0o777) == 0o600
    assert access.tokens_file.read_text() == f"therapist developer {access.token}\n"
    assert access.page_url == f"http://127.0.0.1:18000/#token={access.token}"
    assert prepare_access(tmp_path, 18_000).token != access.token  # fresh on every run
    inputs = PlanInputs(
        devices=("sim1",), seed=0, connect="tcp/127.0.0.1:7447", model_path=None,
        model_version=0, recordings_dir=tmp_path, log_dir=tmp_path,
        control_plane_port=18_000, control_plane_database=access.database,
        control_plane_tokens=access.tokens_file,
    )  # fmt: skip
    [service] = plan(["control_plane"], inputs)
    argv = service.spec.argv
    assert argv[argv.index("--port") + 1] == "18000"
    assert argv[argv.index("--tokens-file") + 1] == str(access.tokens_file)
    assert "--development" in argv
    assert service.ready_keys == ("orthosis/sim1/alive/control_plane",)


def test_every_motor_command_source_has_a_watchdog_name() -> None:
    # A source without a name (it was "calibration") made every status read an HTTP 500.
    sources = get_args(MotorCommandMessage.model_fields["source"].annotation)
    assert "calibration" in sources
    board = DeviceStatusBoard(1.0)
    names = {}
    for seq, source in enumerate(sources):
        board.motor_command(
            MotorCommandMessage(
                device="d1", seq=seq, sensor_time_ns=seq * MS,
                command=MotorCommand.RETRACT_TENDON, source=source,
            )
        )  # fmt: skip
        names[source] = board.status("d1", 0).watchdog
    assert "unknown" not in names.values(), names
    assert names["calibration"] == "calibration"
