"""The therapist's side of a soak: threshold changes, snapshots saved and restored, and
calibrations, through the control plane's HTTP API with the token ``orthosis up`` wrote."""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

REQUEST_TIMEOUT_S = 60.0


def therapist_token(state_dir: Path) -> str:
    """The development token of this run (``<state>/control-plane/tokens``)."""
    line = (state_dir / "control-plane" / "tokens").read_text().split()
    return line[2]


@dataclass
class Therapist:
    client: httpx.Client
    devices: list[str]
    rng: random.Random
    snapshots: list[int] = field(default_factory=list)
    done: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def of(cls, url: str, token: str, devices: list[str], rng: random.Random) -> Therapist:
        client = httpx.Client(
            base_url=url,
            headers={"Authorization": f"Bearer {token}"},
            timeout=REQUEST_TIMEOUT_S,
        )
        return cls(client, devices, rng)

    def close(self) -> None:
        self.client.close()

    def act(self) -> dict[str, Any]:
        """One action, chosen at random; what was asked and what came back."""
        device = self.rng.choice(self.devices)
        choices = ["thresholds", "thresholds", "save_snapshot", "calibrate"]
        if self.snapshots:
            choices.append("restore_snapshot")
        action = self.rng.choice(choices)
        try:
            response = self._request(action, device)
            outcome: dict[str, Any] = {"status": response.status_code}
            if response.status_code >= 400:
                outcome["error"] = response.text[:300]
            elif action == "save_snapshot":
                self.snapshots.append(int(response.json()["id"]))
        except httpx.HTTPError as error:
            outcome = {"status": None, "error": f"{type(error).__name__}: {error}"[:300]}
        record = {"action": action, "device": device, **outcome}
        self.done.append(record)
        return record

    def wait_until_no_calibration(self, timeout_s: float) -> bool:
        """Wait until no device calibrates (a fault's hold is then the pipeline's, not the
        protocol's); False if one still ran after ``timeout_s`` or the API did not answer."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                states = [
                    self.client.get(f"/api/devices/{device}/calibration").json().get("state")
                    for device in self.devices
                ]
            except (httpx.HTTPError, ValueError):
                return False
            if not any(state in ("running", "training") for state in states):
                return True
            time.sleep(0.5)
        return False

    def _request(self, action: str, device: str) -> httpx.Response:
        if action == "thresholds":
            thresholds = {
                c: round(self.rng.uniform(0.45, 0.6), 3) for c in ("relax", "open", "close")
            }
            return self.client.put(f"/api/devices/{device}/thresholds", json=thresholds)
        if action == "save_snapshot":
            name = f"soak-{len(self.done)}"
            return self.client.post(f"/api/devices/{device}/snapshots", json={"name": name})
        if action == "restore_snapshot":
            return self.client.post(f"/api/snapshots/{self.rng.choice(self.snapshots)}/restore")
        return self.client.post(f"/api/devices/{device}/calibration", json={"protocol": "practice"})
