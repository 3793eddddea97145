// The control plane's page: plain JavaScript, no build step, nothing fetched from the
// network but this server's own /api. The token comes from the URL fragment (#token=...,
// what `orthosis up` prints) or a prompt, and is kept in sessionStorage only.
"use strict";

const TOKEN_KEY = "orthosis-control-plane-token";
const CLASSES = ["relax", "open", "close"];
const COLOURS = { relax: "#5b6b7f", open: "#1f8a4c", close: "#c2410c" };
const PLOT_SECONDS = 10;
const STATUS_PERIOD_MS = 2000;
const CALIBRATION_PERIOD_MS = 250;

const state = {
  token: null,
  device: null,
  stream: null,
  points: [],            // {t: ms (performance.now), p: [relax, open, close]}
  thresholds: { relax: 0.5, open: 0.5, close: 0.5 },
  thresholdsInFlight: false,
  thresholdsQueued: false,
  calibrationTimer: null,
  overrides: new Map(),  // device -> the state of its "hold to open" button (see below)
};

const $ = (id) => document.getElementById(id);

// --- token -----------------------------------------------------------------------------------

function takeToken() {
  const fragment = new URLSearchParams(window.location.hash.replace(/^#/, ""));
  const fromUrl = fragment.get("token");
  if (fromUrl) {
    sessionStorage.setItem(TOKEN_KEY, fromUrl);
    // Keep the token out of the address bar, the history and screenshots.
    history.replaceState(null, "", window.location.pathname + window.location.search);
  }
  let token = sessionStorage.getItem(TOKEN_KEY);
  if (!token) {
    token = (window.prompt("Bearer token for the control plane:") || "").trim();
    if (token) sessionStorage.setItem(TOKEN_KEY, token);
  }
  return token || null;
}

// --- errors ----------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

function describeDetail(detail) {
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    // FastAPI's 422: [{loc: ["body", "relax"], msg: "..."}] -> "relax: ..."
    return detail
      .map((item) => {
        const where = (item.loc || []).filter((part) => part !== "body").join(".");
        return where ? `${where}: ${item.msg}` : String(item.msg);
      })
      .join("; ");
  }
  return JSON.stringify(detail);
}

const STATUS_TEXT = {
  401: "Not signed in: the token is missing or unknown",
  403: "Not allowed: this token may only read",
  404: "Not found",
  409: "Conflict",
  422: "Invalid input",
  502: "The pipeline answered with something unusable",
  504: "The pipeline did not confirm in time",
};

function showError(error) {
  const box = $("error");
  let text = String(error && error.message ? error.message : error);
  if (error instanceof ApiError) {
    const heading = STATUS_TEXT[error.status] || `HTTP ${error.status}`;
    text = `${heading} (${error.status}): ${error.message}`;
  }
  box.textContent = text;
  box.hidden = false;
}

function clearError() {
  $("error").hidden = true;
  $("error").textContent = "";
}

async function api(method, path, body, options = {}) {
  const headers = { Authorization: `Bearer ${state.token}` };
  const init = { method, headers, ...options };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (error) {
    throw new ApiError(0, `the control plane cannot be reached (${error.message})`);
  }
  const text = await response.text();
  let data = null;
  if (text) {
    try {
      data = JSON.parse(text);
    } catch (_error) {
      data = text;
    }
  }
  if (!response.ok) {
    const detail = data && data.detail !== undefined ? describeDetail(data.detail) : text;
    throw new ApiError(response.status, detail || response.statusText);
  }
  return data;
}

// --- devices and status ------------------------------------------------------------------------

const enc = encodeURIComponent;

async function loadDevices() {
  const asked = performance.now();
  const devices = await api("GET", "/api/devices");
  // First: the emergency buttons never wait for (or fail with) the selected device's panels.
  showOverrides(devices, asked);
  const select = $("device");
  const known = new Set(devices.map((d) => d.device));
  const current = state.device && known.has(state.device) ? state.device : null;
  const labels = devices.map((d) => `${d.device}${d.online ? "" : " (offline)"}`);
  const shown = Array.from(select.options, (option) => option.textContent);
  // Rebuilt only when the list changed, so that an open picker is not reset under the hand.
  if (labels.join("\n") !== shown.join("\n")) {
    select.replaceChildren(
      ...devices.map((d, i) => {
        const option = document.createElement("option");
        option.value = d.device;
        option.textContent = labels[i];
        return option;
      })
    );
  }
  const chosen = current || (devices.length ? devices[0].device : null);
  if (chosen) select.value = chosen;
  if (chosen !== state.device) await selectDevice(chosen);
  const status = devices.find((d) => d.device === state.device);
  if (status) showStatus(status);
}

function showStatus(status) {
  $("watchdog").textContent = status.watchdog;
  $("model-version").textContent = status.model_version ?? "–";
  $("oracle-updates").textContent = status.oracle_updates ?? "–";
  if (status.applied_version !== null && status.applied_version !== undefined) {
    $("applied-version").textContent = status.applied_version;
  }
  $("config-version").textContent = status.config_version;
}

async function selectDevice(device) {
  state.device = device;
  state.points = [];
  if (state.stream) state.stream.close();
  state.stream = null;
  if (!device) return;
  openStream(device);
  await Promise.all([loadConfig(), loadSnapshots(), loadCalibration()]);
}

// --- live stream -------------------------------------------------------------------------------

function openStream(device) {
  const url = `/api/devices/${enc(device)}/stream?token=${enc(state.token)}`;
  const source = new EventSource(url);
  state.stream = source;
  $("stream-state").textContent = "connecting";
  source.onopen = () => { $("stream-state").textContent = "live"; };
  source.onerror = () => {
    // EventSource reconnects by itself; a 401/404 closes it for good.
    $("stream-state").textContent =
      source.readyState === EventSource.CLOSED ? "closed (check the token)" : "reconnecting";
  };
  source.addEventListener("intent", (event) => {
    if (state.stream !== source) return;
    const item = JSON.parse(event.data);
    state.points.push({ t: performance.now(), p: item.probabilities });
    $("intent").textContent = item.intent;
    $("motor").textContent = item.motor_command ? item.motor_command.replace("_", " ") : "–";
    $("model-version").textContent = item.model_version;
  });
}

function drawPlot() {
  const canvas = $("plot");
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth;
  const height = canvas.clientHeight;
  if (canvas.width !== Math.round(width * ratio)) canvas.width = Math.round(width * ratio);
  if (canvas.height !== Math.round(height * ratio)) canvas.height = Math.round(height * ratio);
  const g = canvas.getContext("2d");
  g.setTransform(ratio, 0, 0, ratio, 0, 0);
  g.clearRect(0, 0, width, height);
  const now = performance.now();
  const span = PLOT_SECONDS * 1000;
  while (state.points.length && now - state.points[0].t > span) state.points.shift();
  const pad = 24;
  const x = (t) => pad + ((t - (now - span)) / span) * (width - 2 * pad);
  const y = (p) => height - pad - p * (height - 2 * pad);
  g.strokeStyle = "#d8dde3";
  g.lineWidth = 1;
  g.font = "12px system-ui, sans-serif";
  g.fillStyle = "#5f6b7a";
  for (const p of [0, 0.5, 1]) {
    g.beginPath();
    g.moveTo(pad, y(p));
    g.lineTo(width - pad, y(p));
    g.stroke();
    g.fillText(p.toFixed(1), 2, y(p) + 4);
  }
  CLASSES.forEach((name, index) => {
    g.strokeStyle = COLOURS[name];
    g.setLineDash([6, 5]);
    g.lineWidth = 1.5;
    g.beginPath();
    g.moveTo(pad, y(state.thresholds[name]));
    g.lineTo(width - pad, y(state.thresholds[name]));
    g.stroke();
    g.setLineDash([]);
    g.lineWidth = 2;
    g.beginPath();
    state.points.forEach((point, i) => {
      const px = x(point.t);
      const py = y(point.p[index]);
      if (i === 0) g.moveTo(px, py);
      else g.lineTo(px, py);
    });
    g.stroke();
  });
  requestAnimationFrame(drawPlot);
}

// --- thresholds -------------------------------------------------------------------------------

function showThresholds() {
  for (const name of CLASSES) {
    $(`threshold-${name}`).value = state.thresholds[name];
    $(`threshold-${name}-value`).textContent = Number(state.thresholds[name]).toFixed(2);
  }
}

async function loadConfig() {
  const config = await api("GET", `/api/devices/${enc(state.device)}/config`);
  state.thresholds = { ...config.thresholds };
  showThresholds();
  $("config-version").textContent = config.config_version;
  $("applied-version").textContent = config.applied_version ?? "–";
}

// One change in flight at a time; a slider moved meanwhile sends its latest values after.
async function sendThresholds() {
  if (state.thresholdsInFlight) {
    state.thresholdsQueued = true;
    return;
  }
  state.thresholdsInFlight = true;
  $("threshold-state").textContent = "waiting for inference…";
  try {
    const body = {
      relax: Number($("threshold-relax").value),
      open: Number($("threshold-open").value),
      close: Number($("threshold-close").value),
    };
    const answer = await api("PUT", `/api/devices/${enc(state.device)}/thresholds`, body);
    $("config-version").textContent = answer.config_version;
    $("applied-version").textContent = answer.applied_version;
    $("threshold-state").textContent = `(applied ${new Date().toLocaleTimeString()})`;
    clearError();
  } catch (error) {
    $("threshold-state").textContent = "not applied";
    showError(error);
  } finally {
    state.thresholdsInFlight = false;
    if (state.thresholdsQueued) {
      state.thresholdsQueued = false;
      sendThresholds();
    }
  }
}

function wireSliders() {
  for (const name of CLASSES) {
    const slider = $(`threshold-${name}`);
    slider.addEventListener("input", () => {
      state.thresholds[name] = Number(slider.value);
      $(`threshold-${name}-value`).textContent = Number(slider.value).toFixed(2);
    });
    slider.addEventListener("change", () => sendThresholds());
  }
}

// --- snapshots --------------------------------------------------------------------------------

async function loadSnapshots() {
  const snapshots = await api("GET", `/api/devices/${enc(state.device)}/snapshots`);
  const rows = snapshots.map((snapshot) => {
    const row = document.createElement("tr");
    row.dataset.testid = `snapshot-${snapshot.id}`;
    const cells = [
      snapshot.id,
      snapshot.name + (snapshot.automatic ? " (auto)" : ""),
      snapshot.model_version,
      snapshot.oracle_updates,
      snapshot.created_by,
    ];
    for (const value of cells) {
      const cell = document.createElement("td");
      cell.textContent = value;
      row.append(cell);
    }
    if (snapshot.note) row.title = snapshot.note;
    const action = document.createElement("td");
    const restore = document.createElement("button");
    restore.type = "button";
    restore.textContent = "Restore";
    restore.dataset.testid = `snapshot-restore-${snapshot.id}`;
    restore.addEventListener("click", () => restoreSnapshot(snapshot));
    action.append(restore);
    row.append(action);
    return row;
  });
  $("snapshot-list").replaceChildren(...rows);
}

async function saveSnapshot(event) {
  event.preventDefault();
  try {
    const snapshot = await api("POST", `/api/devices/${enc(state.device)}/snapshots`, {
      name: $("snapshot-name").value,
      note: $("snapshot-note").value,
    });
    $("snapshot-result").textContent =
      `saved #${snapshot.id} "${snapshot.name}" (model version ${snapshot.model_version})`;
    $("snapshot-name").value = "";
    $("snapshot-note").value = "";
    clearError();
    await loadSnapshots();
  } catch (error) {
    showError(error);
  }
}

async function restoreSnapshot(snapshot) {
  if (!window.confirm(`Restore snapshot #${snapshot.id} "${snapshot.name}" on ${state.device}?`)) {
    return;
  }
  try {
    const answer = await api("POST", `/api/snapshots/${snapshot.id}/restore`);
    $("snapshot-result").textContent =
      `restored #${snapshot.id}: model version ${answer.model_version} now in force`;
    clearError();
    await loadSnapshots();
  } catch (error) {
    showError(error);
  }
}

// --- calibration ------------------------------------------------------------------------------

function showCalibration(status) {
  const running = status.state === "running" || status.state === "training";
  $("calibration-state").textContent = status.state + (status.protocol ? ` (${status.protocol})` : "");
  $("calibration-start").disabled = running;
  $("calibration-cancel").disabled = !running;
  const cue = $("cue");
  cue.className = "cue" + (status.instruction ? ` ${status.instruction}` : "");
  if (status.state === "running") {
    cue.textContent = status.cue || "Get ready…";
  } else if (status.state === "training") {
    cue.textContent = "Thank you: training the model…";
  } else if (status.state === "done") {
    cue.textContent = "Calibration done";
  } else {
    cue.textContent = "–";
  }
  const remaining = status.cue_remaining_s !== null && status.cue_remaining_s !== undefined
    ? `, ${Math.ceil(status.cue_remaining_s)} s left` : "";
  $("calibration-step").textContent =
    status.steps ? `step ${status.step} of ${status.steps}${running ? remaining : ""}` : "";
  $("calibration-motor").textContent =
    running && status.motor_command ? `motor: ${status.motor_command.replace("_", " ")}` : "";
  $("calibration-progress").value = status.progress;
  let result = "";
  if (status.state === "done") {
    result = `snapshot #${status.snapshot_id} deployed as model version ${status.model_version}`;
  } else if (status.state === "failed") {
    result = `failed: ${status.error}`;
  } else if (status.state === "cancelled") {
    result = "cancelled: the motor is held, nothing was deployed";
  }
  $("calibration-result").textContent = result;
  if (running && !state.calibrationTimer) {
    state.calibrationTimer = setInterval(pollCalibration, CALIBRATION_PERIOD_MS);
  }
  if (!running && state.calibrationTimer) {
    clearInterval(state.calibrationTimer);
    state.calibrationTimer = null;
    if (status.state === "done") loadSnapshots().catch(showError);
  }
}

async function loadCalibration() {
  showCalibration(await api("GET", `/api/devices/${enc(state.device)}/calibration`));
}

async function pollCalibration() {
  try {
    await loadCalibration();
  } catch (error) {
    showError(error);
  }
}

async function startCalibration() {
  try {
    const status = await api("POST", `/api/devices/${enc(state.device)}/calibration`, {
      protocol: $("calibration-protocol").value,
    });
    clearError();
    showCalibration(status);
  } catch (error) {
    showError(error);
  }
}

async function cancelCalibration() {
  try {
    showCalibration(await api("DELETE", `/api/devices/${enc(state.device)}/calibration`));
    clearError();
  } catch (error) {
    showError(error);
  }
}

// --- hold to open ----------------------------------------------------------------------------
// One button per device. Pressed while a pointer (or Space/Enter) is down on it; every way a
// hold can end releases it: pointerup, pointercancel, pointerleave, the button losing focus,
// the window losing focus, the page being hidden or closed. Requests go one at a time per
// device, so that a release can never overtake its press on the way to the server.

function overrideEntry(device) {
  return state.overrides.get(device);
}

function showOverrides(devices, asked) {
  const names = devices.map((d) => d.device);
  const list = $("override-list");
  // Rebuilt only when the devices change: never pull a button from under a holding finger.
  if (names.join("\n") !== Array.from(state.overrides.keys()).join("\n")) {
    for (const device of state.overrides.keys()) {
      if (!names.includes(device)) holdOverride(device, false);
    }
    const kept = new Map();
    list.replaceChildren(
      ...names.map((device) => {
        const entry = state.overrides.get(device) || makeOverride(device);
        kept.set(device, entry);
        return entry.element;
      })
    );
    state.overrides = kept;
  }
  for (const status of devices) {
    const entry = overrideEntry(status.device);
    // What the server published (by this page or another), unless this page has sent a
    // change since the status was asked for (the status would be older than its answer).
    if (entry && !entry.inFlight && !entry.pending && entry.answeredAt < asked) {
      entry.sent = Boolean(status.therapist_override);
    }
    if (entry) renderOverride(entry);
  }
}

function makeOverride(device) {
  const element = document.createElement("div");
  element.className = "override";
  const button = document.createElement("button");
  button.type = "button";
  button.className = "hold";
  button.textContent = `Hold to open ${device}`;
  button.dataset.testid = `override-${device}`;
  button.setAttribute("aria-pressed", "false");
  const label = document.createElement("span");
  label.className = "override-state muted";
  label.dataset.testid = `override-state-${device}`;
  element.append(button, label);
  // wanted: held on this page; sent: what the server published (null: unknown); pending: a
  // change of wanted not sent yet (every press is sent, even when the server says pressed
  // already: a motor bridge restarted meanwhile learns it).
  const entry = {
    device, element, button, label, wanted: false, sent: false, pending: false, inFlight: false,
    answeredAt: -Infinity,
  };

  button.addEventListener("pointerdown", (event) => {
    if (event.button !== 0) return;  // the primary button, a finger or a pen only
    event.preventDefault();
    holdOverride(device, true);
  });
  for (const type of ["pointerup", "pointercancel", "pointerleave", "lostpointercapture", "blur"]) {
    button.addEventListener(type, () => holdOverride(device, false));
  }
  button.addEventListener("keydown", (event) => {
    if ((event.key === " " || event.key === "Enter") && !event.repeat) {
      event.preventDefault();
      holdOverride(device, true);
    }
  });
  button.addEventListener("keyup", (event) => {
    if (event.key === " " || event.key === "Enter") holdOverride(device, false);
  });
  button.addEventListener("contextmenu", (event) => event.preventDefault());  // long press
  return entry;
}

function renderOverride(entry) {
  entry.button.classList.toggle("held", entry.wanted);
  entry.button.setAttribute("aria-pressed", String(entry.wanted));
  let text = "released";
  if (entry.inFlight) text = "sending…";
  else if (entry.sent === null) text = "unknown: press and let go to release";
  else if (entry.sent) text = "pressed: the hand opens";
  entry.label.textContent = text;
  entry.label.classList.toggle("pressed", entry.sent === true);
}

function holdOverride(device, pressed) {
  const entry = overrideEntry(device);
  if (!entry || entry.wanted === pressed) return;  // e.g. pointerleave right after pointerup
  entry.wanted = pressed;
  entry.pending = true;
  renderOverride(entry);
  sendOverride(entry);
}

async function sendOverride(entry) {
  if (entry.inFlight || !entry.pending) return;
  entry.pending = false;
  entry.inFlight = true;
  const pressed = entry.wanted;
  let ok = false;
  try {
    // keepalive: a release sent as the page closes still reaches the server.
    const answer = await api("PUT", `/api/devices/${enc(entry.device)}/override`,
      { pressed }, { keepalive: true });
    entry.sent = answer.pressed;
    ok = true;
    clearError();
  } catch (error) {
    entry.sent = null;  // not known: the next change is sent, whatever it is
    showError(error);
  } finally {
    entry.inFlight = false;
    entry.answeredAt = performance.now();
    renderOverride(entry);
  }
  // Changed meanwhile (released while the press travelled): send the latest. Not after a
  // failure, which would retry forever; the next press or release tries again.
  if (ok && entry.pending) sendOverride(entry);
}

function releaseAllOverrides(event) {
  const leaving = event && event.type === "pagehide";
  for (const entry of state.overrides.values()) {
    if (leaving && entry.inFlight && entry.wanted) {
      // The page is going: no time to wait for the press's answer before the release.
      entry.wanted = false;
      entry.pending = false;
      api("PUT", `/api/devices/${enc(entry.device)}/override`, { pressed: false },
        { keepalive: true }).catch(() => {});
    } else {
      holdOverride(entry.device, false);
    }
  }
}

// --- start ------------------------------------------------------------------------------------

async function refresh() {
  try {
    await loadDevices();
  } catch (error) {
    showError(error);
  }
}

function main() {
  state.token = takeToken();
  $("forget-token").addEventListener("click", () => {
    sessionStorage.removeItem(TOKEN_KEY);
    window.location.reload();
  });
  if (!state.token) {
    showError("No token: open the page with #token=... or enter one when asked.");
    return;
  }
  $("device").addEventListener("change", (event) => {
    selectDevice(event.target.value).catch(showError);
  });
  wireSliders();
  $("snapshot-form").addEventListener("submit", saveSnapshot);
  $("calibration-start").addEventListener("click", startCalibration);
  $("calibration-cancel").addEventListener("click", cancelCalibration);
  window.addEventListener("blur", releaseAllOverrides);
  window.addEventListener("pagehide", releaseAllOverrides);
  document.addEventListener("visibilitychange", () => {
    if (document.visibilityState === "hidden") releaseAllOverrides();
  });
  requestAnimationFrame(drawPlot);
  refresh();
  setInterval(refresh, STATUS_PERIOD_MS);
}

main();
