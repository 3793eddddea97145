"""The real datasets in ../shared/data (present on some machines only: a test that needs one
is skipped without it), and the adaptive model that the live = offline tests and benchmarks
train on the lab recordings."""

from __future__ import annotations

from pathlib import Path

import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings
from orthosis.algorithm.methods import train
from orthosis.datasets.roam_csv import load_roam_csv
from orthosis.model.model_file import Model

# ../shared beside the checkout, as in CI.
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LAB = DATA / "roam-orthosis" / "2022_12_14"


def real_folder(folder: Path) -> Path:
    """``folder`` below ``DATA``; the calling test is skipped when it is not there."""
    if not folder.is_dir():
        pytest.skip(f"real data not present: {folder}")
    return folder


def lab_csv(name: str) -> Path:
    """``LAB / name``; the calling test is skipped when the real data is not there."""
    path = LAB / name
    if not path.is_file():
        pytest.skip(f"real data not present: {LAB}")
    return path


def adaptive_lab_model() -> Model:
    """DSSM-partial trained on jx_02_short at seed 3. A small pool and a lower "unconfident"
    bound make the oracle update many times within a replayed stretch (16 times in the first
    2500 ticks of jx_00), so that a test also proves that updates take effect at the same
    tick live as offline."""
    algorithm = AlgorithmConfig(oracle=OracleSettings(pool_size=40, unconfident_entropy=0.5))
    return train(
        "dssm-partial", load_roam_csv(LAB / "jx_02_short.csv"), seed=3, algorithm=algorithm
    )


def truncated_copy(source: Path, target: Path, rows: int) -> Path:
    """The header and the first ``rows`` data rows of a lab CSV (a test input in tmp_path)."""
    with source.open() as lines, target.open("w") as out:
        for index, line in enumerate(lines):
            if index > rows:
                break
            out.write(line)
    return target
