"""Source selectors, the real-data study on synthetic data folders and on one real subject,
``orthosis study real`` through its CLI functions, and ``orthosis evaluate`` on selectors."""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orthosis.algorithm.methods import parse_method, train
from orthosis.algorithm.threshold_suggestion import suggest_thresholds
from orthosis.datasets.recording_source import load_source, parse_index_ranges, parse_source
from orthosis.errors import InvalidInputError
from orthosis.model.model_file import Method
from orthosis.recording import Recording
from orthosis.studies.evaluation import (
    EvaluationRow,
    evaluate,
    load_recording,
    run_model,
    summarise,
)
from orthosis.studies.metrics import motor_command_accuracy, rank_sum_greater
from orthosis.studies.real_data_study import (
    ALWAYS_EXTEND,
    CEILING_ENSEMBLE,
    CEILING_LDA,
    REFERENCES,
    protocols,
    rows_of_rule,
    run_study,
    summarise_rows,
)
from orthosis_services.cli import study_command
from tests.real_data import DATA
from tests.unit.dataset_files import synthetic_myoarmband_folder

HEADER = ",gt,time_elapsed," + ",".join(f"emg{i}" for i in range(8))


def study_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="orthosis study")
    study_command.add_arguments(parser)
    return parser.parse_args(list(argv))


# --- selectors ---------------------------------------------------------------------------


def test_index_ranges() -> None:
    assert parse_index_ranges("reps", "0-2,7") == (0, 1, 2, 7)
    assert parse_index_ranges("reps", "3") == (3,)
    for bad, problem in [
        ("2-0", "runs backwards"),
        ("a", "is not N or N-M"),
        ("1,1", "names an index twice"),
        ("", "is not N or N-M"),
    ]:
        with pytest.raises(InvalidInputError, match=re.escape(problem)):
            parse_index_ranges("reps", bad)


def test_parse_source(tmp_path: Path) -> None:
    selector = parse_source("data/S1/day1#reps=0-2#seconds=1.5-")
    assert selector.path == Path("data/S1/day1")
    assert selector.reps == (0, 1, 2)
    assert selector.seconds == (1.5, math.inf)
    assert selector.suffix == "#reps=0-2#seconds=1.5-"
    assert parse_source("x.csv").seconds is None
    literal = tmp_path / "odd#name.csv"
    literal.write_text("")
    assert parse_source(str(literal)).path == literal  # an existing path is taken as written
    for text, problem in [
        ("d#rep=1", "'rep=1' is not a selector"),
        ("d#reps", "'reps' is not a selector"),
        ("d#reps=1#reps=2", "selector 'reps' is given twice"),
        ("d#seconds=5-2", "need 0 <= START < END"),
        ("d#seconds=30", "expected START-END or START-"),
    ]:
        with pytest.raises(InvalidInputError, match=re.escape(problem)):
            parse_source(text)


def lab_csv(path: Path, rows: int) -> Path:
    lines = [HEADER]
    for i in range(rows):
        label = (i // 100) % 3
        emg = [10 + 40 * (label == 1 and c < 4) + 40 * (label == 2 and c >= 4) for c in range(8)]
        lines.append(",".join([str(i), str(label), f"{i * 0.01:.2f}", *map(str, emg)]))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_seconds_selector_on_a_lab_csv(tmp_path: Path) -> None:
    path = lab_csv(tmp_path / "jx_09.csv", 600)
    first = load_recording(f"{path}#seconds=0-2")
    rest = load_recording(f"{path}#seconds=2-")
    assert first.name == "jx_09#seconds=0-2"
    assert (first.n_ticks, rest.n_ticks) == (200, 400)
    whole = load_recording(path)
    np.testing.assert_array_equal(np.vstack([first.features, rest.features]), whole.features)
    np.testing.assert_array_equal(rest.tick_time_ns[:1], [2_000_000_000])
    with pytest.raises(InvalidInputError, match=r"window 7-inf s selects no tick \(it lasts 6.00"):
        load_recording(f"{path}#seconds=7-")
    with pytest.raises(
        InvalidInputError, match=re.escape("selector 'reps' does not apply to a lab .csv")
    ):
        load_recording(f"{path}#reps=1")
    with pytest.raises(InvalidInputError, match="no such file or folder"):
        load_recording(tmp_path / "missing.csv")
    with pytest.raises(InvalidInputError, match="not a recording source"):
        load_recording(tmp_path)


# --- the study on synthetic data folders -------------------------------------------------


def synthetic_myoarmband(root: Path, subjects: tuple[str, ...]) -> Path:
    """Separable holds (open on channels 0-3, close on 4-7) for every session folder."""
    rng = np.random.default_rng(2)
    for subject in subjects:
        for folder in ("training0", "Test0", "Test1"):
            synthetic_myoarmband_folder(root / "myoarmband" / subject / folder, rng, 600)
    return root


def test_absent_data_folders_are_skipped_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    found, skipped = protocols(tmp_path)
    assert found == []
    assert skipped == [
        f"lab: skipped, no data folder at {tmp_path / 'roam-orthosis' / '2022_12_14'}",
        f"myodisco: skipped, no data folder at {tmp_path / 'myodisco'}",
        f"myoarmband: skipped, no data folder at {tmp_path / 'myoarmband'}",
    ]
    assert study_command.run(study_args("real", "--data", str(tmp_path))) == 2
    err = capsys.readouterr().err
    assert "note: myodisco: skipped, no data folder" in err
    assert "no data found" in err
    with pytest.raises(InvalidInputError, match="unknown data set 'emg'"):
        protocols(tmp_path, ["emg"])


def test_study_on_synthetic_folders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = synthetic_myoarmband(tmp_path, ("A", "B"))
    json_path, markdown = tmp_path / "study.json", tmp_path / "study.md"
    args = study_args(
        "real",
        "--data",
        str(root),
        "--seeds",
        "0",
        "1",
        "--json",
        str(json_path),
        "--markdown",
        str(markdown),
    )
    assert study_command.run(args) == 0
    out = capsys.readouterr()
    assert "note: lab: skipped" in out.err
    assert "running cote-allard A" in out.err
    document = json.loads(json_path.read_text())
    assert markdown.read_text().strip() == out.out.strip()
    rows = document["results"]
    methods = [
        "se-full",
        "se-partial",
        "sm-partial",
        "dssm-partial",
        "aligned-dssm",
        "tracking-dssm",
        CEILING_LDA,
        CEILING_ENSEMBLE,
        ALWAYS_EXTEND,
    ]
    assert {(r["subject"], r["session"]) for r in rows} == {
        (s, t) for s in "AB" for t in ("Test0", "Test1")
    }
    assert sorted({r["method"] for r in rows}) == sorted(methods)
    for row in rows:
        if row["method"] == ALWAYS_EXTEND:
            assert 0.4 < row["accuracy"] < 0.6
        else:  # separable holds: only the transitions cost accuracy
            assert row["accuracy"] > 0.9, row
        seeded = ("sm-partial", "dssm-partial", "aligned-dssm", "tracking-dssm", CEILING_ENSEMBLE)
        seeds = 2 if row["method"] in seeded else 1
        assert len(row["seed_accuracies"]) == seeds
    summary = {s["method"]: s for s in document["summary"]["cote-allard"]}
    assert summary["dssm-partial"]["p_value_vs_reference"] is None
    assert summary["aligned-dssm"]["origin"] == "ours"
    assert summary["tracking-dssm"]["origin"] == "ours"
    assert summary["dssm-partial"]["origin"] == "paper"
    assert summary[ALWAYS_EXTEND]["p_value_vs_reference"] < 0.05
    assert "| A | Test0 |" in out.out
    # Every method at both threshold rules, the references at 0.5 only.
    rules: dict[str, list[str]] = {}
    for row in rows:
        rules.setdefault(row["method"], []).append(row["threshold_rule"])
    for method, seen in rules.items():
        expected = ["0.5"] * 4 if method in REFERENCES else ["0.5", "suggested"] * 4
        assert sorted(seen) == sorted(expected), method
    suggested = {s["method"]: s for s in document["summary_suggested"]["cote-allard"]}
    assert set(suggested) == set(summary)
    assert suggested[ALWAYS_EXTEND] == summary[ALWAYS_EXTEND]  # the same 0.5 rows
    assert suggested["dssm-partial"]["p_value_vs_reference"] is None
    assert "With suggested thresholds, over all of them:" in out.out
    assert out.out.count("| method | mean ± std |") == 2


def test_suggested_rows_run_at_each_methods_own_calibration_suggestion(tmp_path: Path) -> None:
    root = synthetic_myoarmband(tmp_path, ("A",))
    result = run_study(root, [0, 4], datasets=["myoarmband"])
    (protocol,), _ = protocols(root, ["myoarmband"])
    assert protocol.full is not None
    calibration, full = load_source(protocol.calibration), load_source(protocol.full)
    test = load_source(protocol.tests[0][1])
    assert test.labels is not None
    cases: tuple[tuple[Method, Recording, tuple[int, ...]], ...] = (
        ("se-full", full, (0,)),
        ("dssm-partial", calibration, (0, 4)),
    )
    for method, source, seeds in cases:
        row = next(
            r
            for r in result.rows
            if (r.method, r.session, r.threshold_rule) == (method, "Test0", "suggested")
        )
        accuracies = []
        for seed in seeds:
            thresholds = suggest_thresholds(method, source, seed=seed).thresholds
            assert thresholds.as_tuple() == row.seed_thresholds[seeds.index(seed)]
            model = train(method, source, seed=seed)
            commands = run_model(model, test, thresholds).commands
            accuracies.append(motor_command_accuracy(commands, test.labels))
        assert row.seed_accuracies == tuple(accuracies)
    at_default = [r for r in result.rows if r.threshold_rule == "0.5"]
    assert all(t == (0.5, 0.5, 0.5) for r in at_default for t in r.seed_thresholds)
    with pytest.raises(InvalidInputError, match="one threshold rule at a time"):
        summarise_rows(result.rows)


def test_summaries_use_the_evaluation_statistics(tmp_path: Path) -> None:
    root = synthetic_myoarmband(tmp_path, ("A",))
    result = run_study(root, [0], datasets=["myoarmband"])
    at_default = rows_of_rule(result.rows, "0.5")
    summaries = {s.method: s for s in summarise_rows(at_default)}
    methods = [r for r in at_default if r.method in ("se-partial", "dssm-partial")]
    expected = summarise(
        [EvaluationRow(parse_method(r.method), r.session, r.accuracy, 0, r.ticks) for r in methods]
    )
    assert summaries["se-partial"].mean == expected[0].mean
    assert summaries["se-partial"].p_value_vs_reference == expected[0].p_value_vs_reference
    ceiling = [r.accuracy for r in at_default if r.method == CEILING_LDA]
    dssm = [r.accuracy for r in at_default if r.method == "dssm-partial"]
    assert summaries[CEILING_LDA].mean == pytest.approx(float(np.mean(ceiling)))
    # assert_equal treats NaN (no difference to test) as equal to NaN.
    np.testing.assert_equal(
        summaries[CEILING_LDA].p_value_vs_reference, rank_sum_greater(dssm, ceiling)
    )
    with pytest.raises(InvalidInputError, match="at least one ensemble seed"):
        run_study(root, [])


def test_evaluate_cli_accepts_selectors(tmp_path: Path) -> None:
    root = synthetic_myoarmband(tmp_path, ("A",))
    session = root / "myoarmband" / "A"
    command = [
        sys.executable,
        "-m",
        "orthosis_services.cli.main",
        "evaluate",
        "--train",
        f"{session / 'training0'}#cycles=0",
        "--train-full",
        str(session / "training0"),
        "--test",
        str(session / "Test0"),
        f"{session / 'Test1'}#cycles=1-2#seconds=1-",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert "trained on A/training0#cycles=0" in done.stdout
    assert "A/Test1#cycles=1-2#seconds=1-" in done.stdout
    bad = subprocess.run(
        [*command[:5], f"{session / 'training0'}#cycles=9", "--test", str(session / "Test0")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 1
    assert "cycle 9 is not one of [0, 1, 2, 3]" in bad.stderr


# --- one real subject --------------------------------------------------------------------


@pytest.mark.data
def test_study_on_one_real_subject(tmp_path: Path) -> None:
    if not (DATA / "myoarmband" / "Male0").is_dir():
        pytest.skip(f"real data not present: {DATA / 'myoarmband' / 'Male0'}")
    json_path = tmp_path / "male0.json"
    args = study_args(
        "real",
        "--data",
        str(DATA),
        "--datasets",
        "myoarmband",
        "--subjects",
        "Male0",
        "--seeds",
        "0",
        "--json",
        str(json_path),
    )
    assert study_command.run(args) == 0
    every = json.loads(json_path.read_text())["results"]
    assert len(every) == (6 * 2 + 3) * 2  # six methods at both threshold rules, references
    rows = [r for r in every if r["threshold_rule"] == "0.5"]
    by_key = {(r["method"], r["session"]): r for r in rows}
    assert len(rows) == 9 * 2  # six methods (ours included), three references
    # The same number from the evaluator on the same selectors.
    session = DATA / "myoarmband" / "Male0"
    direct = evaluate(
        train_recording=load_recording(f"{session / 'training0'}#cycles=0"),
        tests=[load_recording(session / "Test0")],
        methods=["se-partial", "dssm-partial", "aligned-dssm"],
        seed=0,
    )
    for row in direct:
        assert by_key[(row.method, "Test0")]["accuracy"] == row.motor_command_accuracy
    # Male0's held gestures are easy: every method and the ceiling are far above "never move".
    for (method, _), row in by_key.items():
        floor = 0.4 if method == ALWAYS_EXTEND else 0.9
        assert row["accuracy"] > floor, row
