"""``mcap doctor`` of the ``pymcap-cli`` package on a file the project wrote: the check every
test that writes MCAP runs, so that what Foxglove and other tools open is valid MCAP."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

PYMCAP_CLI = Path(sys.executable).parent / "pymcap-cli"


def assert_doctor_passes(path: Path) -> None:
    result = subprocess.run(
        [str(PYMCAP_CLI), "doctor", str(path)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert result.returncode == 0, f"mcap doctor rejects {path}:\n{result.stdout}{result.stderr}"
