// slcapture workbench: plain JavaScript over the v1 API (no build step).
"use strict";

const $ = (id) => document.getElementById(id);
const state = { device: null, session: null, job: null, calibration: null, preview: null };

function headers(json) {
  const h = {};
  const key = $("apikey").value.trim();
  if (key) h["Authorization"] = "Bearer " + key;
  if (json) h["Content-Type"] = "application/json";
  return h;
}

function status(text, bad) {
  $("status").textContent = text;
  $("status").className = bad ? "bad" : "";
}

async function api(method, path, body) {
  const resp = await fetch(path, {
    method, headers: headers(body !== undefined),
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const type = resp.headers.get("content-type") || "";
  const data = type.includes("json") ? await resp.json() : await resp.blob();
  if (!resp.ok) {
    const msg = data && data.error ? data.error.message : resp.status + " " + resp.statusText;
    status(msg, true);
    throw new Error(msg);
  }
  return data;
}

async function blobUrl(path) {
  const blob = await api("GET", path);
  return URL.createObjectURL(blob);
}

// -- devices and live preview ------------------------------------------------------------
async function loadDevices() {
  const devices = await api("GET", "/v1/devices");
  const sel = $("device");
  sel.innerHTML = "";
  for (const d of devices) {
    const o = document.createElement("option");
    o.value = d.id;
    o.textContent = d.id + " — " + (d.available ? (d.info.model || d.uri) : "unavailable");
    sel.appendChild(o);
  }
  if (devices.length) selectDevice(devices[0].id, devices);
  else status("no devices configured", true);
}

function selectDevice(id, devices) {
  state.device = id;
  $("device").value = id;
  const d = (devices || []).find((x) => x.id === id);
  if (d) {
    $("emitter").textContent = "Emitter: " + (d.emitter ? "on" : "off");
    $("devinfo").textContent = d.available ? d.uri + (d.calibration_id ? " · " + d.calibration_id : "")
                                           : "unavailable: " + d.error;
  }
}

async function refreshPreview() {
  if (!state.device) return;
  try {
    const url = await blobUrl("/v1/devices/" + state.device + "/preview.jpg");
    const img = $("preview");
    if (img.dataset.url) URL.revokeObjectURL(img.dataset.url);
    img.src = url;
    img.dataset.url = url;
  } catch (e) { /* shown in the status line */ }
}

async function toggleEmitter() {
  const on = !$("emitter").textContent.endsWith("on");
  const r = await api("PUT", "/v1/devices/" + state.device + "/emitter", { on });
  $("emitter").textContent = "Emitter: " + (r.emitter ? "on" : "off");
}

// -- calibration session -----------------------------------------------------------------
function renderCoverage(cov) {
  return cov.bins.map((b) => b.from_m.toFixed(2) + "–" + b.to_m.toFixed(2) + " m: " +
                      "■".repeat(b.shots) + (b.shots ? "" : "·")).join("   ");
}

function renderShots(shots) {
  const ol = $("shots");
  ol.innerHTML = "";
  for (const s of shots) {
    const li = document.createElement("li");
    li.textContent = s.feedback.distance_m.toFixed(3) + " m, tilt " +
                     s.feedback.tilt_deg.toFixed(1) + "° ";
    const del = document.createElement("button");
    del.textContent = "delete";
    del.onclick = async () => {
      const sess = await api("DELETE", "/v1/calibration-sessions/" + state.session + "/shots/" + s.id);
      renderShots(sess.shots);
    };
    li.appendChild(del);
    ol.appendChild(li);
  }
  $("solve").disabled = shots.length < 2;
}

async function newSession() {
  const typed = $("cb-none").checked;
  const body = { device_id: state.device, checkerboard: typed ? null : {
    cols: +$("cb-cols").value, rows: +$("cb-rows").value, square_m: +$("cb-square").value } };
  const s = await api("POST", "/v1/calibration-sessions", body);
  state.session = s.id;
  $("session-id").textContent = s.id;
  $("shot").disabled = false;
  $("feedback").textContent = s.coverage.advice;
  $("feedback").className = "panel";
  renderShots(s.shots);
}

async function takeShot() {
  $("shot").disabled = true;
  status("capturing…");
  try {
    let body;
    if ($("cb-none").checked) {
      const normal = $("pl-normal").value.split(",").map(Number);
      body = { reference_plane: { normal, distance_m: +$("pl-dist").value } };
    }
    const r = await api("POST", "/v1/calibration-sessions/" + state.session + "/shots", body);
    const fb = r.feedback;
    const lines = [];
    if (fb.board_found === false) lines.push("board NOT found");
    if (fb.board_found === true) lines.push("board found");
    if (r.accepted) lines.push("distance " + fb.distance_m.toFixed(3) + " m, tilt " +
                               fb.tilt_deg.toFixed(1) + "°");
    for (const w of fb.warnings || []) lines.push("⚠ " + w);
    lines.push("coverage: " + renderCoverage(fb.coverage));
    lines.push("next: " + fb.next);
    $("feedback").textContent = lines.join("\n");
    $("feedback").className = "panel " + (r.accepted ? "ok" : "bad");
    const sess = await api("GET", "/v1/calibration-sessions/" + state.session);
    renderShots(sess.shots);
    status("shot " + (r.accepted ? "kept" : "not kept"));
  } finally {
    $("shot").disabled = false;
  }
}

async function solve() {
  const job = await api("POST", "/v1/calibration-sessions/" + state.session + "/solve", {});
  state.job = job.id;
  $("job").hidden = false;
  $("activate").hidden = true;
  pollJob();
}

async function pollJob() {
  if (!state.job) return;
  const j = await api("GET", "/v1/jobs/" + state.job);
  $("job-progress").value = j.progress;
  $("job-stage").textContent = j.state + " · " + j.stage + (j.error ? " · " + j.error : "");
  if (j.state === "done") {
    state.calibration = j.result.calibration_id;
    $("activate").hidden = false;
    $("job-stage").textContent += " · calibration " + state.calibration;
    state.job = null;
  } else if (j.state === "failed" || j.state === "cancelled") {
    state.job = null;
  } else {
    setTimeout(pollJob, 500);
  }
}

async function activate() {
  await api("PUT", "/v1/devices/" + state.device + "/calibration",
            { calibration_id: state.calibration });
  status("calibration " + state.calibration + " active on " + state.device);
  loadDevices();
}

// -- station -----------------------------------------------------------------------------
async function tare() {
  const st = $("station-id").value.trim();
  const r = await api("POST", "/v1/stations/" + encodeURIComponent(st) + "/tare",
                      { device_id: state.device });
  $("measure-result").textContent = "floor at " + r.distance_m.toFixed(3) + " m, tilt " +
                                    r.tilt_deg.toFixed(1) + "°";
}

async function measureNow() {
  $("measure").disabled = true;
  status("measuring…");
  try {
    const r = await api("POST", "/v1/dimensioning",
                        { device_id: state.device, station_id: $("station-id").value.trim() });
    const cm = r.size_m.map((v) => (v * 100).toFixed(1)).join(" × ");
    $("measure-result").textContent = "box " + cm + " cm in " + r.elapsed_s.toFixed(2) + " s" +
      (r.floor_check && r.floor_check.moved ? "\n⚠ the floor moved since the tare" : "");
    status("measured " + r.id);
    await loadMeasurements();
  } finally {
    $("measure").disabled = false;
  }
}

async function loadMeasurements() {
  const st = $("station-id").value.trim();
  const r = await api("GET", "/v1/measurements?limit=10&station_id=" + encodeURIComponent(st));
  const tbody = $("measurements").querySelector("tbody");
  tbody.innerHTML = "";
  for (const m of r.items) {
    const tr = document.createElement("tr");
    tr.className = "measurement";
    tr.dataset.id = m.id;
    const when = document.createElement("td");
    when.textContent = new Date(m.created_at).toLocaleTimeString();
    const size = document.createElement("td");
    size.textContent = m.size_m.map((v) => (v * 100).toFixed(1)).join(" × ");
    const ov = document.createElement("td");
    const img = document.createElement("img");
    img.alt = "overlay of " + m.id;
    blobUrl(m.overlay_url).then((u) => { img.src = u; }).catch(() => {});
    ov.appendChild(img);
    tr.append(when, size, ov);
    tbody.appendChild(tr);
  }
}

// -- wiring ------------------------------------------------------------------------------
function guard(fn) {
  return () => fn().catch((e) => status(e.message, true));
}

window.addEventListener("DOMContentLoaded", () => {
  $("apikey").value = localStorage.getItem("slcapture.key") || "";
  $("apikey").onchange = () => { localStorage.setItem("slcapture.key", $("apikey").value.trim());
                                 guard(loadDevices)(); };
  $("device").onchange = guard(async () => selectDevice($("device").value,
                                                        await api("GET", "/v1/devices")));
  $("emitter").onclick = guard(toggleEmitter);
  $("cb-none").onchange = () => { $("plane-row").hidden = !$("cb-none").checked; };
  $("new-session").onclick = guard(newSession);
  $("shot").onclick = guard(takeShot);
  $("solve").onclick = guard(solve);
  $("activate").onclick = guard(activate);
  $("tare").onclick = guard(tare);
  $("measure").onclick = guard(measureNow);
  $("station-id").onchange = guard(loadMeasurements);
  guard(async () => {
    const h = await api("GET", "/v1/health");
    status("slcapture " + h.version);
    await loadDevices();
    await loadMeasurements();
  })();
  state.preview = setInterval(refreshPreview, 1000);
});
