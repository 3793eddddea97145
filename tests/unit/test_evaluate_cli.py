"""``orthosis evaluate`` end to end: the real lab recordings, its JSON, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.real_data import LAB

HEADER = ",gt,time_elapsed,current_time,current_task," + ",".join(f"emg{i}" for i in range(8))


def orthosis(*args: str | Path) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "orthosis_services.cli.main", *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)


def lab(name: str) -> Path:
    path = LAB / f"{name}.csv"
    if not path.is_file():
        pytest.skip(f"real data not present: {path}")
    return path


def small_csv(path: Path, rows: int = 600, *, bad: tuple[int, str, str] | None = None) -> Path:
    """A labelled envelope recording: holds of relax, open, close with separable channels."""
    lines = [HEADER]
    for i in range(rows):
        label = (i // 200) % 3
        emg = [
            10 + 40 * (label == 1 and c < 4) + 40 * (label == 2 and c >= 4) + i % 3
            for c in range(8)
        ]
        cells = [str(i), str(label), f"{i * 0.01:.3f}", "0", "None", *map(str, emg)]
        if bad is not None and bad[0] == i + 1:
            column = HEADER.split(",").index(bad[1])
            cells[column] = bad[2]
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.data
def test_lab_evaluation_prints_the_table_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "results.json"
    tests = [lab(name) for name in ("jx_00", "jx_01", "jx_30", "jx_60")]
    result = orthosis("evaluate", "--train", lab("jx_02_short"), "--test", *tests, "--json", out)
    assert result.returncode == 0, result.stderr
    assert "se-full skipped" in result.stdout
    for method in (
        "se-partial",
        "sm-partial",
        "dssm-partial",
        "aligned-dssm (ours)",
        "tracking-dssm (ours)",
    ):
        assert method in result.stdout
    document = json.loads(out.read_text())
    rows = document["results"]
    assert {(r["method"], r["recording"]) for r in rows} == {
        (m, t)
        for m in ("se-partial", "sm-partial", "dssm-partial", "aligned-dssm", "tracking-dssm")
        for t in ("jx_00", "jx_01", "jx_30", "jx_60")
    }
    for row in rows:
        assert 0.0 <= row["motor_command_accuracy"] <= 1.0
        assert isinstance(row["oracle_updates"], int)
        ours = ("aligned-dssm", "tracking-dssm")
        assert row["origin"] == ("ours" if row["method"] in ours else "paper")
        if row["method"] not in ("dssm-partial", *ours):
            assert row["oracle_updates"] == 0
            assert row["realignments"] == []
    # The unrotated sessions are far easier than the rotated ones, for every method.
    by = {(r["method"], r["recording"]): r["motor_command_accuracy"] for r in rows}
    for method in ("se-partial", "sm-partial", "dssm-partial"):
        assert min(by[method, "jx_00"], by[method, "jx_01"]) > max(
            by[method, "jx_30"], by[method, "jx_60"]
        )
    # Ours re-aligns the rotated sessions (and only turns them, never the calibration order
    # for good) and then beats the paper's reference there.
    shifts = {r["recording"]: r["realignments"] for r in rows if r["method"] == "aligned-dssm"}
    for rotated in ("jx_30", "jx_60"):
        assert shifts[rotated]
        assert shifts[rotated][-1]["shift"] != 0
        assert by["aligned-dssm", rotated] > by["dssm-partial", rotated] + 0.2


@pytest.mark.data
def test_fixed_subsets_and_se_full(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    result = orthosis(
        "evaluate", "--train", lab("jx_02_short"), "--train-full", lab("jx_01"),
        "--test", lab("jx_00"), "--methods", "se-full", "sm-partial",
        "--subsets", "0,1,2;3,4,5;6,7", "--thresholds", "0.5,0.5,0.5", "--json", out,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = json.loads(out.read_text())["results"]
    assert sorted(r["method"] for r in rows) == ["se-full", "sm-partial"]


def test_synthetic_files_evaluate_and_are_reproducible(tmp_path: Path) -> None:
    train, test = small_csv(tmp_path / "train.csv"), small_csv(tmp_path / "test.csv", 1800)
    outputs = []
    for name in ("a.json", "b.json"):
        result = orthosis(
            "evaluate", "--train", train, "--test", test, "--seed", "4", "--json", tmp_path / name
        )
        assert result.returncode == 0, result.stderr
        outputs.append(json.loads((tmp_path / name).read_text())["results"])
    assert outputs[0] == outputs[1]
    # Separable by design: only the median filter's 13-tick lag after each change is wrong.
    assert all(row["motor_command_accuracy"] > 0.9 for row in outputs[0])


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ((17, "emg3", "abc"), "row 17, column 'emg3'"),
        ((5, "gt", "7"), "row 5, column 'gt'"),
        ((9, "emg0", "nan"), "row 9, column 'emg0'"),
        ((30, "time_elapsed", "0.001"), "row 30, column 'time_elapsed'"),
    ],
)
def test_bad_csv_gives_one_line_error_and_writes_nothing(
    tmp_path: Path, bad: tuple[int, str, str], message: str
) -> None:
    train = small_csv(tmp_path / "train.csv")
    test = small_csv(tmp_path / "broken.csv", bad=bad)
    out = tmp_path / "results.json"
    result = orthosis("evaluate", "--train", train, "--test", test, "--json", out)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "broken.csv" in lines[0]
    assert message in lines[0]
    assert not out.exists()
    assert result.stdout == ""


def test_missing_column_is_named(tmp_path: Path) -> None:
    path = tmp_path / "short.csv"
    path.write_text(",gt,time_elapsed,emg0,emg1\n0,0,0.0,1,2\n")
    result = orthosis("evaluate", "--train", path, "--test", path)
    assert result.returncode == 1
    assert "short.csv" in result.stderr
    assert "emg2" in result.stderr


@pytest.mark.parametrize(
    "arguments",
    [
        ["--methods", "magic"],
        ["--subsets", "0,x"],
        ["--thresholds", "0.5,2"],
    ],
)
def test_bad_flags_are_refused(tmp_path: Path, arguments: list[str]) -> None:
    train = small_csv(tmp_path / "train.csv")
    result = orthosis("evaluate", "--train", train, "--test", train, *arguments)
    assert result.returncode == 2
    assert arguments[0] in result.stderr or "magic" in result.stderr


def test_subset_outside_the_features_is_refused(tmp_path: Path) -> None:
    train = small_csv(tmp_path / "train.csv")
    result = orthosis(
        "evaluate",
        "--train",
        train,
        "--test",
        train,
        "--methods",
        "sm-partial",
        "--subsets",
        "0,42",
    )
    assert result.returncode == 1
    assert "42" in result.stderr


def test_a_trained_model_file_is_evaluated_as_trained(tmp_path: Path) -> None:
    train_csv, test_csv = small_csv(tmp_path / "train.csv"), small_csv(tmp_path / "t.csv", 1800)
    model = tmp_path / "model.json"
    trained = orthosis(
        "train", "--train", train_csv, "--method", "sm-partial", "--seed", "4", "-o", model
    )
    assert trained.returncode == 0, trained.stderr
    from_file = orthosis(
        "evaluate", "--model", model, "--test", test_csv, "--json", tmp_path / "m.json"
    )
    assert from_file.returncode == 0, from_file.stderr
    fresh = orthosis(
        "evaluate", "--train", train_csv, "--test", test_csv, "--methods", "sm-partial",
        "--seed", "4", "--json", tmp_path / "f.json",
    )  # fmt: skip
    assert fresh.returncode == 0, fresh.stderr
    by_file = json.loads((tmp_path / "m.json").read_text())["results"]
    by_training = json.loads((tmp_path / "f.json").read_text())["results"]
    assert by_file == by_training
    assert json.loads((tmp_path / "m.json").read_text())["model_version"] == 0


def test_a_broken_model_file_is_refused(tmp_path: Path) -> None:
    model = tmp_path / "model.json"
    model.write_text('{"format": "orthosis-model", "format_version": 1}')
    result = orthosis("evaluate", "--model", model, "--test", small_csv(tmp_path / "t.csv"))
    assert result.returncode == 1
    assert "model.json" in result.stderr
