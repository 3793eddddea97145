"""Offline DSSM-partial throughput: vectorised batch engine vs the per-sample engine, same run.

    uv run python -m tests.benchmarks.engine_throughput [--ticks 1000000] [--json PATH]

η = 10 learners in both scenarios:
- ``lab``: trained on the lab's jx_02_short, run on jx_00, jx_01, jx_30, jx_60 repeated to
  ``--ticks`` (skipped when ../shared/data is absent); oracle updates are rare, as on real data.
- ``update-heavy``: a synthetic subject with a weak view whose learner is never confident,
  so the oracle updates about every 150 ticks — the worst case for the chunked engine,
  which must cut its chunk at every update.
Single-threaded BLAS is forced so the figures are per core. The batch engine's first call
(compiling its kernels, or loading them from numba's on-disk cache) is timed apart and kept
out of the throughput. ``--json`` writes the lab figures as ``samples_per_s`` (batch engine)
and ``baseline_samples_per_s`` (per-sample engine, same run), and every scenario's.
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from orthosis.algorithm.algorithm_config import AlgorithmConfig  # noqa: E402
from orthosis.algorithm.batch import run_stream  # noqa: E402
from orthosis.algorithm.ensemble import Ensemble, random_subsets  # noqa: E402
from orthosis.algorithm.methods import train  # noqa: E402
from orthosis.algorithm.streaming import DeviceStream  # noqa: E402
from orthosis.datasets.roam_csv import load_roam_csv  # noqa: E402
from tests.real_data import LAB  # noqa: E402
from tests.unit.stream_fixtures import subject_and_ensemble  # noqa: E402


def lab_scenario(ticks: int) -> tuple[Ensemble, NDArray[np.float64]] | None:
    if not (LAB / "jx_02_short.csv").exists():
        return None
    calibration = load_roam_csv(LAB / "jx_02_short.csv")
    subsets = random_subsets(8, np.random.default_rng(0), ensemble_sizes=(10, 10))
    model = train("dssm-partial", calibration, subsets=subsets)
    tests = [load_roam_csv(LAB / f"jx_{name}.csv").features for name in ("00", "01", "30", "60")]
    stream = np.concatenate(tests)
    stream = np.tile(stream, (ticks // stream.shape[0] + 1, 1))[:ticks]
    return model.ensemble, model.standardiser.transform(stream)


def heavy_scenario(ticks: int) -> tuple[Ensemble, NDArray[np.float64]]:
    rng = np.random.default_rng(2024)
    subject, ensemble = subject_and_ensemble(rng, random_learners=(7, 7))
    features, _ = subject.stream(rng, ticks)
    return ensemble, features


def first_call_seconds(ensemble: Ensemble, features: NDArray[np.float64]) -> float:
    """The batch engine's first call on a few ticks: kernel compilation or cache load."""
    started = time.perf_counter()
    run_stream(ensemble, AlgorithmConfig(), features[:64])
    return time.perf_counter() - started


def measure(
    name: str, ensemble: Ensemble, features: NDArray[np.float64], repeats: int, per_sample: int
) -> dict[str, Any]:
    config = AlgorithmConfig()
    best = float("inf")
    updates = 0
    for _ in range(repeats):
        started = time.perf_counter()
        updates = run_stream(ensemble, config, features).oracle_updates
        best = min(best, time.perf_counter() - started)
    batch_rate = features.shape[0] / best
    best_per_sample = float("inf")
    rows = features[:per_sample]
    for _ in range(repeats):
        stream = DeviceStream(ensemble, config)
        started = time.perf_counter()
        for row in rows:
            stream.step(row)
        best_per_sample = min(best_per_sample, time.perf_counter() - started)
    per_sample_rate = len(rows) / best_per_sample
    print(
        f"{name:13s} eta={ensemble.size} ticks={features.shape[0]:,} updates={updates:,}  "
        f"batch {batch_rate:11,.0f}/s  per-sample {per_sample_rate:7,.0f}/s  "
        f"ratio {batch_rate / per_sample_rate:6,.0f}x"
    )
    return {
        "eta": ensemble.size,
        "ticks": features.shape[0],
        "oracle_updates": updates,
        "samples_per_s": batch_rate,
        "baseline_samples_per_s": per_sample_rate,
        "ratio": batch_rate / per_sample_rate,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--ticks", type=int, default=1_000_000)
    parser.add_argument("--per-sample-ticks", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    args = parser.parse_args()
    load = os.getloadavg()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, numpy {np.__version__}; best of {args.repeats}; "
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    heavy = heavy_scenario(args.ticks)
    compile_s = first_call_seconds(*heavy)
    print(f"first batch call (kernel compile or cache load): {compile_s:.2f} s, not counted")
    scenarios: dict[str, Any] = {}
    lab = lab_scenario(args.ticks)
    if lab is None:
        print("lab           skipped: ../shared/data is absent")
    else:
        scenarios["lab"] = measure("lab", *lab, args.repeats, args.per_sample_ticks)
    scenarios["update-heavy"] = measure("update-heavy", *heavy, args.repeats, args.per_sample_ticks)
    if args.json is not None:
        headline = scenarios.get("lab", scenarios["update-heavy"])
        report = {
            "scenario": "lab" if "lab" in scenarios else "update-heavy",
            "samples_per_s": headline["samples_per_s"],
            "baseline_samples_per_s": headline["baseline_samples_per_s"],
            "first_call_s": compile_s,
            "load_average": list(load),
            "repeats": args.repeats,
            "scenarios": scenarios,
        }
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
