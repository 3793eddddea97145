"""``orthosis train``: the model it writes is the library's, reproducibly; bad input gives one
line on stderr, a non-zero exit and no file."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from orthosis.algorithm.methods import parse_method, train
from orthosis.model.model_file import load_model
from orthosis.studies.evaluation import load_recording
from orthosis_services.cli import train_command
from tests.unit.test_evaluate_cli import small_csv


def orthosis_train(*argv: str | Path) -> int:
    parser = argparse.ArgumentParser(prog="orthosis train")
    train_command.add_arguments(parser)
    return train_command.run(parser.parse_args([str(arg) for arg in argv]))


@pytest.mark.parametrize("method", ["se-full", "se-partial", "sm-partial", "dssm-partial"])
def test_writes_the_model_the_library_trains(
    tmp_path: Path, method: str, capsys: pytest.CaptureFixture[str]
) -> None:
    recording = small_csv(tmp_path / "calibration.csv")
    out = tmp_path / "model.json"
    assert orthosis_train("--train", recording, "--method", method, "--seed", "3", "-o", out) == 0
    model = load_model(out)
    expected = train(parse_method(method), load_recording(recording), seed=3)
    assert model.document == expected.document
    assert model.document.algorithm.adapt == (method == "dssm-partial")
    assert model.document.training == {"recording": "calibration", "ticks": 600, "seed": 3}
    printed = capsys.readouterr()
    assert printed.err == ""
    assert f"wrote {out}: {method}" in printed.out
    assert not list(tmp_path.glob("*.tmp"))


def test_subsets_and_thresholds_are_stored(tmp_path: Path) -> None:
    recording = small_csv(tmp_path / "calibration.csv")
    out = tmp_path / "model.json"
    code = orthosis_train(
        "--train", recording, "--method", "sm-partial", "--subsets", "0,1,2;3,4;5,6,7",
        "--thresholds", "0.4,0.6,0.7", "-o", out,
    )  # fmt: skip
    assert code == 0
    model = load_model(out)
    assert model.ensemble.subsets == ((0, 1, 2), (3, 4), (5, 6, 7))
    assert model.document.algorithm.thresholds.as_tuple() == (0.4, 0.6, 0.7)
    assert not model.document.algorithm.adapt


def test_same_seed_same_model_and_an_existing_file_is_replaced(tmp_path: Path) -> None:
    recording = small_csv(tmp_path / "calibration.csv")
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    second.write_text("old contents")
    for out in (first, second):
        assert orthosis_train("--train", recording, "--method", "dssm-partial", "-o", out) == 0
    assert first.read_text() == second.read_text()
    other = tmp_path / "c.json"
    assert (
        orthosis_train("--train", recording, "--method", "dssm-partial", "--seed", "1", "-o", other)
        == 0
    )
    assert load_model(other).ensemble.subsets != load_model(first).ensemble.subsets


@pytest.mark.parametrize(
    ("arguments", "code", "message"),
    [
        (["--method", "sm-partial", "--subsets", "0,42"], 1, "42"),
        (["--method", "se-partial", "--subsets", "0,1"], 2, "--subsets applies to"),
    ],
)
def test_bad_training_input_is_one_line_and_writes_nothing(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    arguments: list[str],
    code: int,
    message: str,
) -> None:
    recording = small_csv(tmp_path / "calibration.csv")
    out = tmp_path / "model.json"
    assert orthosis_train("--train", recording, *arguments, "-o", out) == code
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("orthosis train: ")
    assert message in lines[0]
    assert not out.exists()
    assert not list(tmp_path.glob("*.tmp"))


def test_bad_recordings_and_outputs_are_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = small_csv(tmp_path / "broken.csv", bad=(17, "emg3", "abc"))
    out = tmp_path / "model.json"
    notes = tmp_path / "notes.txt"
    notes.write_text("not a recording")
    cases: list[tuple[list[str | Path], str]] = [
        (["--train", broken, "-o", out], "row 17, column 'emg3'"),
        (["--train", tmp_path / "missing.csv", "-o", out], "missing.csv"),
        (["--train", notes, "-o", out], "notes.txt"),
        (
            ["--train", small_csv(tmp_path / "ok.csv"), "-o", tmp_path / "no" / "m.json"],
            "does not exist",
        ),
    ]
    for arguments, message in cases:
        assert orthosis_train("--method", "dssm-partial", *arguments) == 1
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1, lines
        assert message in lines[0]
    assert not out.exists()
    assert not (tmp_path / "no").exists()


def test_usage_errors_exit_with_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recording = small_csv(tmp_path / "calibration.csv")
    with pytest.raises(SystemExit) as usage:
        orthosis_train("--train", recording, "--method", "magic", "-o", tmp_path / "m.json")
    assert usage.value.code == 2
    assert "magic" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        orthosis_train("--train", recording, "--method", "sm-partial")  # no -o
    assert orthosis_train("--train", recording, "--method", "sm-partial", "-o", recording) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()
