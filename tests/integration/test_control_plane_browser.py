"""The control plane's page in a real browser (headless Chromium through Selenium) against
the real services: moving a threshold slider makes inference apply the new config (its
``config_applied`` event on the bus) and the page show the applied version; the calibration
flow shows the protocol's cues in large print and cancels; holding a device's "hold to open"
button presses the therapists' override, letting go (or sliding off) releases it.
Screenshots go to ``tests/artefacts/`` (git-ignored), or ``$ORTHOSIS_TEST_ARTEFACTS``."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from orthosis.wire import keys
from orthosis.wire.messages import Event, MotorCommandMessage, Override
from orthosis_services.control_plane.calibration import practice_protocol
from tests.integration.conftest import Collect, StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    THERAPIST_TOKEN,
    StartControlPlane,
    start_pipeline,
)
from tests.integration.motor_bridge_harness import EXTEND, RETRACT, start_bridge
from tests.integration.test_calibration import wait_for_gateway

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
PAGE_TIMEOUT_S = 60.0

if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
    pytest.skip(
        f"{CHROMIUM} or {CHROMEDRIVER} is not installed "
        "(apt-get install chromium chromium-driver; .ci/run does)",
        allow_module_level=True,
    )

from selenium import webdriver  # noqa: E402 (only once the browser is known to exist)
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.remote.webdriver import WebDriver  # noqa: E402
from selenium.webdriver.remote.webelement import WebElement  # noqa: E402
from selenium.webdriver.support.wait import WebDriverWait  # noqa: E402


def artefacts_directory() -> Path:
    directory = Path(
        os.environ.get("ORTHOSIS_TEST_ARTEFACTS", Path(__file__).parents[1] / "artefacts")
    )
    directory.mkdir(parents=True, exist_ok=True)
    return directory


@pytest.fixture
def browser() -> Iterator[WebDriver]:
    """Headless Chromium from the Debian packages; Selenium Manager never downloads."""
    with tempfile.TemporaryDirectory(prefix="orthosis-chromium-") as profile:
        options = webdriver.ChromeOptions()
        options.binary_location = str(CHROMIUM)
        for argument in (
            "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
            "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
            "--window-size=1280,1400", f"--user-data-dir={profile}",
        ):  # fmt: skip
            options.add_argument(argument)
        driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
        try:
            yield driver
        finally:
            driver.quit()


def by_testid(driver: WebDriver, testid: str) -> WebElement:
    return driver.find_element(By.CSS_SELECTOR, f'[data-testid="{testid}"]')


def wait_text(driver: WebDriver, testid: str, accept: Callable[[str], bool], what: str) -> str:
    """Wait until the element's text satisfies ``accept``; the text."""

    def check(d: WebDriver) -> str | bool:
        text = by_testid(d, testid).text
        return text if accept(text) else False

    try:
        result = str(WebDriverWait(driver, PAGE_TIMEOUT_S, poll_frequency=0.1).until(check))
    except Exception as error:
        shown = by_testid(driver, "error").text
        raise AssertionError(
            f"page never showed {what}: {testid} is {by_testid(driver, testid).text!r}; "
            f"error box {shown!r}"
        ) from error
    return result


def test_slider_change_reaches_inference_and_the_page_shows_the_applied_version(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
    browser: WebDriver,
) -> None:
    events = collect(keys.events(DEVICE), Event)
    start_pipeline(start_service, model_path, with_gateway=False)
    start_service(
        "gateway", "gateway", [DEVICE], "--device", DEVICE, "--source", "simulated",
        "--follow-cues", "--pacing", "realtime",
    )  # fmt: skip
    control_plane = start_control_plane()
    wait_for_gateway(control_plane)
    browser.get(f"{control_plane.base_url}/#token={THERAPIST_TOKEN}")
    assert "token" not in browser.current_url  # taken out of the address bar
    wait_text(browser, "config-version", lambda text: text == "0", "config version 0")
    wait_text(browser, "stream-state", lambda text: text == "live", "the live stream")
    wait_text(browser, "intent", lambda text: text in ("relax", "open", "close"), "an intent")

    slider = by_testid(browser, "threshold-open")
    before = float(slider.get_attribute("value") or "nan")
    # A real drag: press on the thumb's track near its right end and release.
    width = slider.size["width"]
    ActionChains(browser).move_to_element_with_offset(slider, 0, 0).click_and_hold().move_by_offset(
        width // 3, 0
    ).release().perform()
    chosen = float(slider.get_attribute("value") or "nan")
    assert chosen > before, f"the drag did not move the slider ({before} -> {chosen})"

    applied = events.expect(
        lambda e: (
            e.service == "inference"
            and e.kind == "config_applied"
            and abs(e.details["thresholds"]["open"] - chosen) < 1e-9
        ),
        what=f"inference applying open threshold {chosen}",
        timeout_s=PAGE_TIMEOUT_S,
    )
    version = str(applied.details["config_version"])
    wait_text(browser, "applied-version", lambda text: text == version, f"applied {version}")
    assert by_testid(browser, "threshold-open-value").text == f"{chosen:.2f}"
    assert by_testid(browser, "error").is_displayed() is False
    shot = artefacts_directory() / "control-plane-thresholds.png"
    assert browser.save_screenshot(str(shot))
    print(f"screenshot: {shot}")

    # Snapshots: save the current model from the page, then restore it (confirming).
    by_testid(browser, "snapshot-name").send_keys("before calibration")
    by_testid(browser, "snapshot-note").send_keys("from the browser test")
    by_testid(browser, "snapshot-save").click()
    saved = wait_text(browser, "snapshot-result", lambda t: t.startswith("saved #"), "saved")
    snapshot_id = saved.split("#", 1)[1].split(" ", 1)[0]
    wait_text(browser, "snapshot-list", lambda t: "before calibration" in t, "the list")
    by_testid(browser, f"snapshot-restore-{snapshot_id}").click()
    WebDriverWait(browser, PAGE_TIMEOUT_S).until(lambda d: d.switch_to.alert).accept()
    restored = wait_text(
        browser, "snapshot-result", lambda t: t.startswith("restored"), "the restore"
    )
    assert f"#{snapshot_id}" in restored
    assert "now in force" in restored

    # The calibration flow: the subject's cues in large print, then cancel.
    protocol = practice_protocol()
    browser.find_element(By.CSS_SELECTOR, '[data-testid="calibration-protocol"]').send_keys(
        "practice"
    )
    by_testid(browser, "calibration-start").click()
    first = protocol.steps[0].cue
    wait_text(browser, "calibration-cue", lambda text: text == first, f"the cue {first!r}")
    cue_size = float(by_testid(browser, "calibration-cue").value_of_css_property("font-size")[:-2])
    assert cue_size >= 36.0, f"the cue is printed at {cue_size}px"
    second = protocol.steps[1].cue
    wait_text(browser, "calibration-cue", lambda text: text == second, f"the cue {second!r}")
    browser.save_screenshot(str(artefacts_directory() / "control-plane-calibration.png"))
    # Here the banner once read "HTTP 500": the status of a calibration-driven motor failed.
    wait_text(browser, "watchdog", lambda t: t == "calibration", "the calibration driving")
    error = by_testid(browser, "error")
    assert error.is_displayed() is False, f"{error.text}\n{control_plane.service.log()}"
    by_testid(browser, "calibration-cancel").click()
    wait_text(browser, "calibration-state", lambda t: t.startswith("cancelled"), "cancelled")
    events.expect(
        lambda e: e.service == "motor_bridge" and e.kind == "calibration_ended",
        what="the bridge holding the motor after the cancel",
    )
    # No request of the whole session failed: the page shows every error it gets.
    error = by_testid(browser, "error")
    assert error.is_displayed() is False, f"{error.text}\n{control_plane.service.log()}"


def test_holding_the_override_button_opens_the_hand_and_letting_go_releases_it(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    collect: Collect,
    browser: WebDriver,
) -> None:
    commands = collect(keys.motor_command(DEVICE), MotorCommandMessage)
    published = collect(keys.therapist_override(DEVICE), Override)
    # The override needs no intents: pressed and released both drive the motor themselves.
    start_bridge(start_service, [DEVICE])
    control_plane = start_control_plane("--device", DEVICE)
    browser.get(f"{control_plane.base_url}/#token={THERAPIST_TOKEN}")
    state = f"override-state-{DEVICE}"
    wait_text(browser, state, lambda text: text == "released", "the override released")
    button = by_testid(browser, f"override-{DEVICE}")
    assert DEVICE in button.text

    ActionChains(browser).click_and_hold(button).perform()
    assert published.expect(lambda m: True, what="the press").pressed
    pressed = commands.expect(lambda m: m.source == "override", what="the override's command")
    assert pressed.command == RETRACT
    wait_text(browser, state, lambda text: text.startswith("pressed"), "the override pressed")
    assert button.get_attribute("aria-pressed") == "true"
    browser.save_screenshot(str(artefacts_directory() / "control-plane-override.png"))

    ActionChains(browser).release().perform()  # pointerup
    assert not published.expect(lambda m: True, what="the release").pressed
    released = commands.expect(lambda m: m.source == "override", what="the release's command")
    assert released.command == EXTEND
    wait_text(browser, state, lambda text: text == "released", "the override released")

    # Sliding off the button lets go too (pointerleave), the pointer still down.
    ActionChains(browser).click_and_hold(button).perform()
    assert published.expect(lambda m: True, what="the second press").pressed
    ActionChains(browser).move_by_offset(0, 400).perform()
    assert not published.expect(lambda m: True, what="the release by leaving").pressed
    wait_text(browser, state, lambda text: text == "released", "the override released")
    ActionChains(browser).release().perform()
    with control_plane.client() as client:
        audited = [
            (entry["who"], entry["action"])
            for entry in client.get("/api/audit", params={"device": DEVICE}).json()
        ]
    assert audited == [("alice", "override_pressed"), ("alice", "override_released")] * 2
    error = by_testid(browser, "error")
    assert error.is_displayed() is False, f"{error.text}\n{control_plane.service.log()}"


def test_a_wrong_token_is_shown_as_401(
    start_control_plane: StartControlPlane, browser: WebDriver
) -> None:
    control_plane = start_control_plane()
    browser.get(f"{control_plane.base_url}/#token=not-a-known-token-0123456789")
    text = wait_text(browser, "error", lambda t: "401" in t, "a 401 error")
    assert "token" in text
