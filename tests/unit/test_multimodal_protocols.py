"""The multimodal lab protocols (dm, av: EMG and motor position): built as their module
documents from the real files, the EMG-only variant without the motor, a shortened study run
that yields a row for every method, and the pairing of the two variants in the report."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from orthosis.datasets.recording_source import load_source
from orthosis.datasets.roam_csv import emg_only
from orthosis.recording import EMG_FEATURE_NAMES
from orthosis.studies.evaluation import evaluate
from orthosis.studies.multimodal_protocols import (
    CALIBRATION_SECONDS,
    EMG_ONLY,
    SUBJECTS,
    WITH_MOTOR,
    SubjectSessions,
    multimodal_protocols,
    subject_protocols,
    view_effects,
)
from orthosis.studies.real_data_study import (
    ALWAYS_EXTEND,
    CEILING_ENSEMBLE,
    CEILING_LDA,
    SEEDED_METHODS,
    StudyProtocol,
    StudyResult,
    StudyRow,
    lab_protocols,
    protocol_source,
    rows_of_rule,
    run_protocol,
)
from orthosis_services.cli import study_command
from tests.real_data import DATA, truncated_copy


def present(sessions: SubjectSessions) -> Path:
    """The subject's folder below DATA; the calling test is skipped when it is absent."""
    folder = DATA / sessions.folder
    for stem in (sessions.calibration, sessions.other):
        if not (folder / f"{stem}.csv").is_file():
            pytest.skip(f"real data not present: {folder / stem}.csv")
    return folder


def test_absent_files_give_no_protocol(tmp_path: Path) -> None:
    assert multimodal_protocols(tmp_path) == []
    # One session of a subject is not enough: its cross-session test would be missing.
    folder = tmp_path / SUBJECTS[0].folder
    folder.mkdir(parents=True)
    (folder / f"{SUBJECTS[0].calibration}.csv").write_text(",gt\n")
    assert multimodal_protocols(tmp_path) == []


@pytest.mark.data
@pytest.mark.parametrize("sessions", SUBJECTS, ids=lambda s: s.subject)
def test_protocols_are_built_as_documented(sessions: SubjectSessions) -> None:
    folder = present(sessions)
    built = [p for p in lab_protocols(DATA) if p.subject == sessions.subject]
    assert [p.name for p in built] == [WITH_MOTOR, EMG_ONLY]
    assert [p.emg_only for p in built] == [False, True]
    with_motor, emg = built
    assert replace(emg, name=WITH_MOTOR, emg_only=False) == with_motor  # the same protocol
    calibration_file = folder / f"{sessions.calibration}.csv"
    full = sessions.full_seconds
    assert with_motor.calibration == f"{calibration_file}#seconds=0-{CALIBRATION_SECONDS}"
    assert with_motor.full == f"{calibration_file}#seconds=0-{full}"
    assert [source for _, source in with_motor.tests] == [
        f"{calibration_file}#seconds={full}-",
        str(folder / f"{sessions.other}.csv"),
    ]

    calibration = load_source(with_motor.calibration)
    assert calibration.feature_names == (*EMG_FEATURE_NAMES, "motor")
    assert calibration.n_ticks == CALIBRATION_SECONDS * 100
    labels = calibration.labels
    assert labels is not None
    # Every class, and every transition of the protocol cycle (relax → open → relax →
    # close → relax), is in the calibration.
    assert set(labels.tolist()) == {0, 1, 2}
    changes = np.flatnonzero(np.diff(labels)) + 1
    transitions = {(int(labels[i - 1]), int(labels[i])) for i in changes}
    assert transitions >= {(0, 1), (1, 0), (0, 2), (2, 0)}
    # se-full's part ends where the first test begins: no tick is in both.
    whole = load_source(str(calibration_file))
    first_test = load_source(with_motor.tests[0][1])
    assert load_source(with_motor.full).n_ticks + first_test.n_ticks == whole.n_ticks


@pytest.mark.data
def test_motor_moves_in_dm_calibration_but_not_in_av() -> None:
    """The documented reason for the choice of calibration sessions."""
    spans = {}
    for sessions in SUBJECTS:
        present(sessions)
        protocol = subject_protocols(DATA, sessions)[0]
        motor = load_source(protocol.calibration).features[:, -1]
        spans[sessions.subject] = float(np.ptp(motor))
    assert spans["dm"] > 5000  # retracted and extended again (encoder counts)
    assert spans["av"] < 20  # still


def shortened(protocol: StudyProtocol, tmp_path: Path) -> StudyProtocol:
    """The protocol on the first 45 s of its calibration session (calibration 0-40 s,
    se-full 0-42 s, one test 42-45 s), to keep a full run fast."""
    source = Path(protocol.calibration.partition("#")[0])
    short = truncated_copy(source, tmp_path / source.name, 4500)
    return replace(
        protocol,
        calibration=f"{short}#seconds=0-{CALIBRATION_SECONDS}",
        full=f"{short}#seconds=0-42",
        tests=(("42-45 s", f"{short}#seconds=42-"),),
    )


@pytest.mark.data
def test_a_study_run_yields_every_method_in_both_variants(tmp_path: Path) -> None:
    present(SUBJECTS[0])
    every: list[StudyRow] = []
    for protocol in subject_protocols(DATA, SUBJECTS[0]):
        every += run_protocol(shortened(protocol, tmp_path), seeds=(0,))
    assert {r.threshold_rule for r in every} == {"0.5", "suggested"}
    rows = rows_of_rule(every, "0.5")
    expected = {
        "se-full",
        "se-partial",
        *SEEDED_METHODS,
        CEILING_LDA,
        CEILING_ENSEMBLE,
        ALWAYS_EXTEND,
    }
    for name in (WITH_MOTOR, EMG_ONLY):
        assert {r.method for r in rows if r.protocol == name} == expected
    for row in rows:
        assert 0.0 <= row.accuracy <= 1.0
    # The single-LDA EMG methods never read the motor column: the two variants agree.
    by_key = {(r.protocol, r.method): r.accuracy for r in rows}
    for method in ("se-full", "se-partial"):
        assert by_key[(WITH_MOTOR, method)] == by_key[(EMG_ONLY, method)]
    # The study's numbers are the evaluator's on the variant's features (one seed: no mean).
    short = shortened(subject_protocols(DATA, SUBJECTS[0])[0], tmp_path)
    calibration, test = load_source(short.calibration), load_source(short.tests[0][1])
    for name, keep in ((WITH_MOTOR, lambda r: r), (EMG_ONLY, emg_only)):
        (direct,) = evaluate(
            train_recording=keep(calibration), tests=[keep(test)], methods=["sm-partial"]
        )
        assert by_key[(name, "sm-partial")] == direct.motor_command_accuracy
    effects = view_effects(rows)
    assert {e.method for e in effects} == expected
    report = study_command.markdown_report(StudyResult(tuple(every), (), (0,)), "test")
    assert "What the motor view adds" in report


@pytest.mark.data
def test_emg_only_variant_drops_the_motor() -> None:
    present(SUBJECTS[1])
    with_motor, emg = subject_protocols(DATA, SUBJECTS[1])
    for source in (emg.calibration, emg.full, *(s for _, s in emg.tests)):
        assert source is not None
        kept = protocol_source(emg, source)
        everything = protocol_source(with_motor, source)
        assert kept.feature_names == EMG_FEATURE_NAMES
        assert everything.feature_names == (*EMG_FEATURE_NAMES, "motor")
        np.testing.assert_array_equal(kept.features, everything.features[:, :8])
        np.testing.assert_array_equal(kept.labels, everything.labels)


def row(protocol: str, method: str, accuracy: float, updates: float) -> StudyRow:
    return StudyRow(
        protocol,
        "dm",
        "dm_12",
        method,
        accuracy,
        accuracy,
        (0.5, 0.25, 0.75),
        (accuracy,),
        updates,
        100,
    )


def test_view_effects_pair_the_variants() -> None:
    rows = [
        row(WITH_MOTOR, "dssm-partial", 0.8, 4.0),
        row(EMG_ONLY, "dssm-partial", 0.7, 1.0),
        row(WITH_MOTOR, "sm-partial", 0.6, 0.0),  # no EMG-only partner: left out
        row("lab-30s", "dssm-partial", 0.1, 0.0),  # another protocol: ignored
    ]
    (effect,) = view_effects(rows)
    assert effect.method == "dssm-partial"
    assert effect.accuracy == (0.8, 0.7)
    assert effect.accuracy_gain == pytest.approx(0.1)
    assert effect.oracle_updates == (4.0, 1.0)
    assert effect.open_recall == (0.25, 0.25)
