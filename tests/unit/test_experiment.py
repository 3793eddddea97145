"""The synthetic experiment end to end on a small configuration (through the CLI's
``add_arguments`` / ``run``, writing real files), its determinism, and Table II's numbers
checked by hand on made-up rows."""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.algorithm.methods import train
from orthosis.algorithm.threshold_suggestion import suggest_thresholds
from orthosis.model.model_file import Method
from orthosis.recording import Recording
from orthosis.studies.evaluation import run_model
from orthosis.studies.experiment import (
    ExperimentConfig,
    ExperimentRow,
    run_experiment,
    seed_means,
    simulate_subject,
)
from orthosis.studies.experiment_report import markdown_table, rows_of_seed, table_ii
from orthosis.studies.metrics import motor_command_accuracy, rank_sum_greater
from orthosis_services.cli import experiment_command

SMALL = ["--subjects", "2", "--seeds", "0", "1", "--test-recordings", "1"]


def run_cli(*arguments: str) -> int:
    parser = argparse.ArgumentParser(prog="orthosis experiment")
    experiment_command.add_arguments(parser)
    return experiment_command.run(parser.parse_args(list(arguments)))


def test_a_small_experiment_writes_table_ii_as_markdown_and_json_and_fig_3(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "out" / "experiment"  # created, parents too
    assert run_cli(*SMALL, "--output-dir", str(output)) == 0
    markdown = (output / "table2.md").read_text()
    assert markdown == capsys.readouterr().out
    for title in ("ensemble seed 0", "ensemble seed 1", "mean over ensemble seeds 0, 1"):
        assert f"#### Table II, {title}\n" in markdown
        assert f"#### Table II, {title}, suggested thresholds\n" in markdown
    header = "| Controls | S1 | S2 | Average | p-value w/ DSSM-partial |"
    assert markdown.count(header) == 6  # three tables per threshold rule
    for name in ("SE-full", "SE-partial", "SM-partial", "DSSM-partial"):
        assert markdown.count(f"| {name} | ") == 6 + 2 * (name.startswith(("SM", "DSSM")))
    assert "| DSSM-partial |" in markdown
    assert "--subjects 2 --seeds 0 1" in markdown

    document = json.loads((output / "table2.json").read_text())
    assert document["config"]["subjects"] == 2
    rows = document["rows"]
    # subjects × tests × (se + seeded × seeds) × threshold rules
    assert len(rows) == 2 * 1 * (2 + 4 * 2) * 2
    assert {row["threshold_rule"] for row in rows} == {"0.5", "suggested"}
    assert {row["method"] for row in rows} == {
        "se-full",
        "se-partial",
        "sm-partial",
        "dssm-partial",
        "aligned-dssm",
        "tracking-dssm",
    }
    assert "| Aligned-DSSM (ours) |" in markdown
    assert "| Tracking-DSSM (ours) |" in markdown
    assert all(0.0 <= row["accuracy"] <= 1.0 for row in rows)
    titles = [(t["title"], t["threshold_rule"]) for t in document["tables"]]
    assert titles[2] == ("mean over ensemble seeds 0, 1", "0.5")
    assert titles[-1] == ("mean over ensemble seeds 0, 1, suggested thresholds", "suggested")
    assert document["tables"][0]["pooled"]["dssm-partial"]["p_value_vs_dssm_partial"] is None
    assert document["figure"]["subject"] == "S2"  # the last subject, as the paper's S5

    png = output / "fig3-synthetic.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = image.imread(png)
    assert pixels.shape == (1500, 1300, 4)
    assert np.ptp(pixels[..., :3]) > 0.5  # something is drawn
    assert png.stat().st_size < 300_000


def test_the_experiment_is_deterministic_and_its_rows_complete() -> None:
    config = ExperimentConfig(subjects=1, seeds=(3,), test_recordings=2)
    first, second = run_experiment(config), run_experiment(config)
    assert first.rows == second.rows
    assert {(r.test, r.method) for r in first.rows} == {
        (t, m)
        for t in (1, 2)
        for m in (
            "se-full",
            "se-partial",
            "sm-partial",
            "dssm-partial",
            "aligned-dssm",
            "tracking-dssm",
        )
    }
    seeded = ("sm-partial", "dssm-partial", "aligned-dssm", "tracking-dssm")
    assert all(r.seed == (3 if r.method in seeded else None) for r in first.rows)
    trace = first.figure
    assert trace is not None
    assert [title for title, _, _ in trace.conditions] == [
        "arm on table, motor off", "arm off table, motor off", "arm off table, motor on",
    ]  # fmt: skip
    assert trace.confidences.shape == (3, trace.times_s.shape[0])
    assert trace.accuracies["dssm-partial"] == next(
        r.accuracy
        for r in first.rows
        if r.method == "dssm-partial" and r.test == 1 and r.threshold_rule == "0.5"
    )
    for rule in ("0.5", "suggested"):
        assert len([r for r in first.rows if r.threshold_rule == rule]) == 2 * 6


def test_suggested_rows_run_at_the_thresholds_suggested_from_the_training_recording() -> None:
    config = ExperimentConfig(subjects=1, seeds=(3,), test_recordings=1)
    rows = run_experiment(config).rows
    data = simulate_subject(config, 0)
    test = data.tests[0][0]
    assert test.labels is not None
    cases: tuple[tuple[Method, Recording, int], ...] = (
        ("se-full", data.full, 0),
        ("dssm-partial", data.calibration, 3),
    )
    for method, source, seed in cases:
        model = train(method, source, seed=seed)
        suggested = suggest_thresholds(method, source, seed=seed).thresholds
        for rule, thresholds in (("0.5", Thresholds()), ("suggested", suggested)):
            result = run_model(model, test, thresholds)
            row = next(r for r in rows if r.method == method and r.threshold_rule == rule)
            assert row.accuracy == motor_command_accuracy(result.commands, test.labels)


def made_up_rows() -> list[ExperimentRow]:
    """Two subjects, three tests, two seeds; accuracies chosen so that every statistic is
    easy to recompute."""
    rows = []
    bases: tuple[tuple[Method, float], ...] = (
        ("se-full", 0.70),
        ("se-partial", 0.65),
        ("sm-partial", 0.72),
    )
    for s, subject in enumerate(("S1", "S2")):
        for test in (1, 2, 3):
            for method, base in bases:
                seeds: tuple[int | None, ...] = (None,) if method.startswith("se") else (0, 1)
                for seed in seeds:
                    accuracy = base + 0.01 * test + 0.05 * s + (0.02 * seed if seed else 0.0)
                    rows.append(ExperimentRow(subject, s + 1, test, method, seed, accuracy, 0, 100))
            for seed in (0, 1):
                accuracy = 0.80 + 0.02 * test + 0.05 * s - 0.01 * seed
                rows.append(
                    ExperimentRow(
                        subject, s + 1, test, "dssm-partial", seed, accuracy, 2 + seed, 100
                    )
                )
    return rows


def test_table_ii_has_the_papers_statistics() -> None:
    rows = made_up_rows()
    table = table_ii(rows_of_seed(rows, 1), "seed 1")
    assert table.subjects == ("S1", "S2")
    assert table.methods == ("se-full", "se-partial", "sm-partial", "dssm-partial")
    s2_dssm = [0.80 + 0.02 * t + 0.05 - 0.01 for t in (1, 2, 3)]
    cell = table.cells[("dssm-partial", "S2")]
    assert cell.mean == pytest.approx(statistics.mean(s2_dssm))
    assert cell.std == pytest.approx(statistics.stdev(s2_dssm))  # sample std over the tests
    pooled: dict[Method, list[float]] = {}
    for row in rows_of_seed(rows, 1):
        pooled.setdefault(row.method, []).append(row.accuracy)
    others: tuple[Method, ...] = ("se-full", "se-partial", "sm-partial")
    for method in others:
        expected = rank_sum_greater(pooled["dssm-partial"], pooled[method])
        assert table.pooled[method].p_value_vs_reference == pytest.approx(expected)
    assert math.isnan(table.pooled["dssm-partial"].p_value_vs_reference)
    assert table.pooled["dssm-partial"].mean == pytest.approx(
        float(np.mean(pooled["dssm-partial"]))
    )
    assert table.dssm_updates_per_recording == 3.0

    lines = markdown_table(table)
    assert lines[0] == "| Controls | S1 | S2 | Average | p-value w/ DSSM-partial |"
    dssm = next(line for line in lines if line.startswith("| DSSM-partial"))
    assert f"**{100 * cell.mean:.1f} ± {100 * cell.std:.1f}**" in dssm  # best in its column
    assert dssm.endswith("| — |")
    se = next(line for line in lines if line.startswith("| SE-partial"))
    assert "**" not in se


def test_seed_means_average_the_seeded_methods_only() -> None:
    merged = seed_means(made_up_rows())
    assert len(merged) == 2 * 3 * 4
    sm = next(r for r in merged if (r.subject, r.test, r.method) == ("S1", 2, "sm-partial"))
    assert sm.accuracy == pytest.approx((0.74 + 0.76) / 2)
    assert sm.seed is None
    se = next(r for r in merged if (r.subject, r.test, r.method) == ("S2", 3, "se-full"))
    assert se.accuracy == pytest.approx(0.70 + 0.03 + 0.05)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--subjects", "0"], "subjects"),
        (["--figure-subject", "3", "--subjects", "2"], "figure subject 3"),
        (["--figure-test", "4"], "figure test recording 4"),
    ],
)
def test_bad_configurations_exit_2_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], arguments: list[str], message: str
) -> None:
    assert run_cli(*arguments, "--output-dir", str(tmp_path)) == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing ran, nothing written


def test_an_output_dir_that_cannot_be_created_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert run_cli("--output-dir", str(blocker / "sub")) == 1
    assert "cannot create" in capsys.readouterr().err


def test_effects_can_be_switched_off_from_the_command_line() -> None:
    parser = argparse.ArgumentParser()
    experiment_command.add_arguments(parser)
    args = parser.parse_args(["--without", "fatigue", "arm_pose"])
    assert args.without == ["fatigue", "arm_pose"]
    with pytest.raises(SystemExit):
        parser.parse_args(["--without", "tremor"])
