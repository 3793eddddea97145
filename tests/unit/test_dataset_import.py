"""Import of the real data sets into MCAP: each file passes ``mcap doctor``, holds the live
topic layout, and reads back — through the streaming feature stage — as exactly the
recording the data-set loader gives; ``orthosis evaluate`` reads the MCAP like the source."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orthosis.algorithm.methods import train
from orthosis.model.model_file import save_model
from orthosis.studies.evaluation import load_recording
from orthosis.wire import keys
from orthosis_services.cli.main import main as orthosis_main
from orthosis_services.recordings.dataset_import import import_source
from orthosis_services.recordings.errors import RecordingsError
from orthosis_services.recordings.mcap_reader import read_mcap
from orthosis_services.recordings.mcap_recording import load_mcap_recording
from tests.mcap_doctor import assert_doctor_passes
from tests.real_data import DATA

SOURCES = {
    "lab-csv": f"{DATA / 'roam-orthosis' / '2022_09_19' / 'dm_12.csv'}#seconds=0-20",
    "myodisco": f"{DATA / 'myodisco' / 'S1' / 'day1'}#reps=0",
    "myoarmband": f"{DATA / 'myoarmband' / 'Male0' / 'Test0'}#cycles=0",
}


def _require(source: str) -> None:
    if not Path(source.partition("#")[0]).exists():
        pytest.skip(f"real data not present: {source}")


@pytest.mark.data
@pytest.mark.parametrize("kind", sorted(SOURCES))
def test_an_imported_data_set_reads_back_as_the_loaders_recording(
    tmp_path: Path, kind: str
) -> None:
    source = SOURCES[kind]
    _require(source)
    result = import_source(source, tmp_path / f"{kind}.mcap", device="sub1")
    assert_doctor_passes(result.path)
    contents = read_mcap(result.path)
    assert contents.metadata_named("recording")["source_kind"] == kind
    topics = {m.key for m in contents.messages}
    assert keys.sensor("sub1", keys.Modality.EMG) in topics
    assert keys.label("sub1") in topics
    expected = load_recording(source)
    got = load_mcap_recording(result.path)
    assert got.feature_names == expected.feature_names
    np.testing.assert_array_equal(got.tick_time_ns, expected.tick_time_ns)
    np.testing.assert_array_equal(got.features, expected.features)
    assert got.labels is not None
    assert expected.labels is not None
    np.testing.assert_array_equal(got.labels, expected.labels)


@pytest.mark.data
def test_orthosis_evaluate_reads_an_mcap_recording_like_its_source(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lab = DATA / "roam-orthosis" / "2022_12_14"
    _require(str(lab / "jx_01.csv"))
    model_path = tmp_path / "model.json"
    save_model(train("dssm-partial", load_recording(lab / "jx_02_short.csv"), seed=1), model_path)
    test_source = f"{lab / 'jx_01.csv'}#seconds=0-40"
    mcap = import_source(test_source, tmp_path / "jx_01.mcap", device="lab1").path
    tables = []
    for test in (test_source, str(mcap)):
        assert orthosis_main(["evaluate", "--model", str(model_path), "--test", test]) == 0
        output = capsys.readouterr().out
        tables.append([line.split()[-3:] for line in output.splitlines() if "dssm" in line])
    assert tables[0]
    assert tables[0] == tables[1], "the MCAP import evaluates as its source does"
    assert orthosis_main(["recording", "info", str(mcap)]) == 0
    info = capsys.readouterr().out
    assert "orthosis/lab1/sensors/emg" in info
    assert "source_kind = lab-csv" in info


def test_bad_import_sources_are_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(RecordingsError, match="no such file"):
        import_source(str(tmp_path / "missing.csv"), tmp_path / "out.mcap", device="d1")
    folder = tmp_path / "empty"
    folder.mkdir()
    with pytest.raises(RecordingsError, match="not an importable source"):
        import_source(str(folder), tmp_path / "out.mcap", device="d1")
    bad = tmp_path / "bad.csv"
    bad.write_text("time_elapsed,gt\n0.0,banana\n")
    with pytest.raises(RecordingsError, match=r"bad\.csv"):
        import_source(str(bad), tmp_path / "out.mcap", device="d1")
    assert not (tmp_path / "out.mcap").exists()
    with pytest.raises(RecordingsError, match="device id"):
        import_source(str(bad), tmp_path / "out.mcap", device="a/b")
