"""The recorder: record everything of one or more devices into an MCAP file (JSON schemas,
JSON messages), finished on SIGTERM/SIGINT."""

from __future__ import annotations

import argparse

from orthosis_services.bus import run_settings_service, service_parser
from orthosis_services.recorder.service import SERVICE, Recorder
from orthosis_services.recorder.settings import RecorderSettings


def build_parser() -> argparse.ArgumentParser:
    return service_parser(RecorderSettings, SERVICE, __doc__)


def main(argv: list[str] | None = None) -> int:
    return run_settings_service(build_parser(), argv, RecorderSettings, SERVICE, Recorder)
