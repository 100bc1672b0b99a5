// slcapture workbench: plain JavaScript over the v1 API (no build step).
"use strict";

const $ = (id) => document.getElementById(id);
// sessionDevice: the device of the open calibration session — a solve's calibration is
// activated there, whatever device the selector shows meanwhile
const state = { device: null, session: null, sessionDevice: null, sessionBoard: null, job: null,
                calibration: null, calibrationDevice: null, stream: null, previewRetry: null,
                me: null };
const STORE = { key: "slcapture.key", session: "slcapture.session", job: "slcapture.job" };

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
  // keep the device in use (a reload of the list must not fall back to the first one)
  const keep = devices.find((d) => d.id === state.device);
  if (devices.length) selectDevice(keep ? keep.id : devices[0].id, devices);
  else status("no devices configured", true);
}

function selectDevice(id, devices) {
  const changed = state.device !== id;
  state.device = id;
  $("device").value = id;
  if (changed) restartPreview();
  const d = (devices || []).find((x) => x.id === id);
  if (d) {
    $("emitter").textContent = "Emitter: " + (d.emitter ? "on" : "off");
    $("devinfo").textContent = d.available ? d.uri + (d.calibration_id ? " · " + d.calibration_id : "")
                                           : "unavailable: " + d.error;
  }
}

// The live preview is the MJPEG stream, read with fetch() so that the key goes in a header
// (an <img src> could not send it). With a checkerboard session open, the server draws the
// board where it finds it and says so per frame (X-Board-Found).
const CRLF2 = [13, 10, 13, 10];

function indexOfSeq(buf, seq, from) {
  outer: for (let i = from || 0; i <= buf.length - seq.length; i++) {
    for (let j = 0; j < seq.length; j++) if (buf[i + j] !== seq[j]) continue outer;
    return i;
  }
  return -1;
}

function showFrame(jpeg, found) {
  const img = $("preview");
  const url = URL.createObjectURL(new Blob([jpeg], { type: "image/jpeg" }));
  if (img.dataset.url) URL.revokeObjectURL(img.dataset.url);
  img.src = url;
  img.dataset.url = url;
  img.dataset.frames = String(+(img.dataset.frames || 0) + 1);
  const badge = $("board-state");
  badge.hidden = found === null;
  if (found !== null) {
    badge.textContent = found ? "board found" : "board not found";
    badge.className = found ? "ok" : "warn";
  }
}

function boardParam() {
  const cb = state.sessionBoard;
  return cb && state.sessionDevice === state.device ? cb.cols + "x" + cb.rows : null;
}

function restartPreview() {
  if (state.stream) state.stream.abort();
  state.stream = null;
  clearTimeout(state.previewRetry);
  state.previewRetry = setTimeout(() => streamPreview().catch(() => {}), 50);
}

async function streamPreview() {
  if (!state.device) return;
  const ctrl = new AbortController();
  state.stream = ctrl;
  const board = boardParam();
  const url = "/v1/devices/" + state.device + "/preview.mjpg?fps=2" + (board ? "&board=" + board : "");
  try {
    const resp = await fetch(url, { headers: headers(false), signal: ctrl.signal });
    if (!resp.ok) throw new Error(resp.status + " " + resp.statusText);
    const reader = resp.body.getReader();
    let buf = new Uint8Array(0);
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      const next = new Uint8Array(buf.length + value.length);
      next.set(buf);
      next.set(value, buf.length);
      buf = next;
      for (;;) {  // every complete part: headers, blank line, Content-Length bytes, CRLF
        const end = indexOfSeq(buf, CRLF2);
        if (end < 0) break;
        const head = new TextDecoder().decode(buf.slice(0, end));
        const len = +(/Content-Length: *(\d+)/i.exec(head) || [0, -1])[1];
        if (len < 0) { buf = buf.slice(end + 4); continue; }
        if (buf.length < end + 4 + len) break;
        const found = /X-Board-Found: *(\w+)/i.exec(head);
        showFrame(buf.slice(end + 4, end + 4 + len), found ? found[1] === "yes" : null);
        buf = buf.slice(end + 4 + len + 2);
      }
    }
  } catch (e) {
    if (ctrl.signal.aborted) return;
  }
  if (state.stream === ctrl) state.previewRetry = setTimeout(() => streamPreview().catch(() => {}), 1000);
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
  showSession(s);
  $("feedback").textContent = s.coverage.advice;
  $("feedback").className = "panel";
}

function showSession(s) {
  state.session = s.id;
  state.sessionDevice = s.device_id;
  state.sessionBoard = s.checkerboard;
  restartPreview();  // with the session's board drawn
  localStorage.setItem(STORE.session, s.id);
  $("session-id").textContent = s.id + " on " + s.device_id;
  $("shot").disabled = false;
  $("cb-none").checked = !s.checkerboard;
  $("plane-row").hidden = !!s.checkerboard;
  if (s.checkerboard) {
    $("cb-cols").value = s.checkerboard.cols;
    $("cb-rows").value = s.checkerboard.rows;
    $("cb-square").value = s.checkerboard.square_m;
  }
  renderShots(s.shots);
}

async function openSession(id) {
  const s = await api("GET", "/v1/calibration-sessions/" + id);
  if (s.device_id !== state.device) selectDevice(s.device_id, await api("GET", "/v1/devices"));
  showSession(s);
  $("feedback").textContent = "reopened " + s.id + " (" + s.shots.length + " shot(s)) · " +
                              s.coverage.advice;
  $("feedback").className = "panel";
}

async function reopenLatest() {
  const r = await api("GET", "/v1/calibration-sessions?limit=1&device_id=" +
                             encodeURIComponent(state.device));
  if (!r.items.length) { status("no session on " + state.device + " yet", true); return; }
  await openSession(r.items[0].id);
}

async function takeShot() {
  $("shot").disabled = true;
  const t0 = Date.now();
  const tick = () => status("capturing (board with the emitter off, then the dots)… " +
                            Math.round((Date.now() - t0) / 1000) + " s");
  tick();
  const timer = setInterval(tick, 1000);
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
    status("shot " + (r.accepted ? "kept" : "not kept") + " in " +
           ((Date.now() - t0) / 1000).toFixed(1) + " s");
  } finally {
    clearInterval(timer);
    $("shot").disabled = false;
  }
}

async function solve() {
  const job = await api("POST", "/v1/calibration-sessions/" + state.session + "/solve", {});
  state.job = job.id;
  localStorage.setItem(STORE.job, job.id);
  $("job").hidden = false;
  $("activate").hidden = true;
  $("quality").hidden = true;
  pollJob();
}

function fmt(v, digits) { return typeof v === "number" ? v.toFixed(digits) : "–"; }

function renderQuality(q) {
  // the figures to judge a calibration by, before it is activated
  const lines = [
    "images used: " + q.images_used + " · converged: " + (q.converged ? "yes" : "NO"),
    "baseline " + fmt(q.baseline_m * 1000, 1) + " mm · mean cost " + fmt(q.cost_mean, 4),
  ];
  if (q.fd_refined_mean_fd_mm !== undefined)
    lines.push("flatness (refined planes) " + fmt(q.fd_refined_mean_fd_mm, 2) + " mm, least " +
               "squares " + fmt(q.fd_least_squares_mean_fd_mm, 2) + " mm");
  if (typeof q.pattern_coverage === "number")
    lines.push("pattern coverage " + fmt(q.pattern_coverage * 100, 0) + " %");
  $("quality").textContent = lines.join("\n");
  $("quality").className = "quality panel " + (q.converged ? "ok" : "bad");
  $("quality").hidden = false;
}

async function pollJob() {
  if (!state.job) return;
  const j = await api("GET", "/v1/jobs/" + state.job);
  $("job").hidden = false;
  $("job-progress").value = j.progress;
  $("job-stage").textContent = j.state + " · " + j.stage + (j.error ? " · " + j.error : "");
  if (j.state === "done") {
    state.calibration = j.result.calibration_id;
    const s = await api("GET", "/v1/calibration-sessions/" + j.result.session_id);
    state.calibrationDevice = s.device_id;
    renderQuality(j.result.quality || {});
    $("activate").hidden = false;
    $("activate").textContent = "Activate calibration on " + state.calibrationDevice;
    $("job-stage").textContent += " · calibration " + state.calibration;
    state.job = null;
    localStorage.removeItem(STORE.job);
  } else if (j.state === "failed" || j.state === "cancelled") {
    state.job = null;
    localStorage.removeItem(STORE.job);
  } else {
    setTimeout(guard(pollJob), 500);
  }
}

async function activate() {
  // the session's device, not whichever the selector shows now
  const dev = state.calibrationDevice;
  await api("PUT", "/v1/devices/" + dev + "/calibration", { calibration_id: state.calibration });
  await loadDevices();
  status("calibration " + state.calibration + " active on " + dev);
}

// -- station -----------------------------------------------------------------------------
async function tare() {
  const st = $("station-id").value.trim();
  const r = await api("POST", "/v1/stations/" + encodeURIComponent(st) + "/tare",
                      { device_id: state.device });
  $("tare-result").textContent = "tared " + new Date(r.tared_at).toLocaleTimeString() +
    ": floor at " + r.distance_m.toFixed(3) + " m, tilt " + r.tilt_deg.toFixed(1) + "°";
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
    await loadVerifications();
  } finally {
    $("measure").disabled = false;
  }
}

function warnings(m) {
  const w = [];
  if (m.floor_check && m.floor_check.moved) w.push("floor moved " +
    m.floor_check.distance_m.toFixed(3) + " m / " + m.floor_check.angle_deg.toFixed(1) + "°");
  if (!m.floor_check) w.push("station not tared");
  return w;
}

// The full-size view fetches the overlay again rather than reusing the thumbnail's blob URL:
// a thumbnail that has not loaded (or failed to) would otherwise open an empty viewer.
async function showFull(path) {
  const img = $("viewer-img");
  if (img.dataset.url) URL.revokeObjectURL(img.dataset.url);
  const url = await blobUrl(path);
  img.src = url;
  img.dataset.url = url;
  $("viewer").showModal();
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
    const src = document.createElement("td");
    src.textContent = (m.device_id || "recording") + " · " + (m.calibration_id || "?");
    const warn = document.createElement("td");
    warn.className = "warn";
    warn.textContent = warnings(m).join("; ");
    const ov = document.createElement("td");
    const img = document.createElement("img");
    img.alt = "overlay of " + m.id;
    img.title = "click: full size";
    blobUrl(m.overlay_url).then((u) => { img.src = u; }).catch(() => {});
    img.onclick = guard(() => showFull(m.overlay_url));
    ov.appendChild(img);
    tr.append(when, size, src, warn, ov);
    tbody.appendChild(tr);
  }
}

async function loadVerifications() {
  const st = $("station-id").value.trim();
  const tbody = $("verifications").querySelector("tbody");
  // a station that does not exist yet has none: no error on the status line
  const resp = await fetch("/v1/stations/" + encodeURIComponent(st) + "/verifications?limit=5",
                           { headers: headers(false) });
  tbody.innerHTML = "";
  if (!resp.ok) return;
  const r = await resp.json();
  const mm = (xs) => xs.map((v) => (v === null ? "–" : (v * 1000).toFixed(1))).join(" / ");
  for (const v of r.items) {
    const tr = document.createElement("tr");
    tr.className = "verification";
    const cells = [new Date(v.created_at).toLocaleTimeString(), mm(v.reference_m),
                   v.measured + " of " + v.n, mm(v.max_error_m), mm(v.repeatability_m),
                   v.division_m === null ? "none" : "d = " + (v.division_m * 1000) + " mm"];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.appendChild(td);
    }
    tbody.appendChild(tr);
  }
}

async function whoAmI(keysRequired) {
  $("apikey").placeholder = keysRequired ? "required by this server"
                                         : "optional here (loopback, keys not required)";
  state.me = await api("GET", "/v1/me");
  // a station key measures and tares; it cannot calibrate or switch the emitter
  const station = state.me.scope === "station";
  $("calibration").hidden = station;
  $("emitter").disabled = station;
}

// -- wiring ------------------------------------------------------------------------------
function guard(fn) {
  return () => fn().catch((e) => status(e.message, true));
}

window.addEventListener("DOMContentLoaded", () => {
  $("apikey").value = localStorage.getItem(STORE.key) || "";
  $("apikey").onchange = () => { localStorage.setItem(STORE.key, $("apikey").value.trim());
                                 restartPreview(); guard(start)(); };
  $("device").onchange = guard(async () => selectDevice($("device").value,
                                                        await api("GET", "/v1/devices")));
  $("emitter").onclick = guard(toggleEmitter);
  $("cb-none").onchange = () => { $("plane-row").hidden = !$("cb-none").checked; };
  $("new-session").onclick = guard(newSession);
  $("reopen").onclick = guard(reopenLatest);
  $("shot").onclick = guard(takeShot);
  $("solve").onclick = guard(solve);
  $("activate").onclick = guard(activate);
  $("tare").onclick = guard(tare);
  $("measure").onclick = guard(measureNow);
  $("station-id").onchange = guard(async () => { await loadMeasurements(); await loadVerifications(); });
  guard(start)();
});

async function start() {
  const h = await api("GET", "/v1/health");
  status("slcapture " + h.version);
  await whoAmI(h.keys_required);
  await loadDevices();
  // a reload keeps the calibration session (and a solve still running)
  const sid = localStorage.getItem(STORE.session);
  if (sid && !state.session && state.me.scope !== "station") {
    try { await openSession(sid); } catch (e) { localStorage.removeItem(STORE.session); }
  }
  const job = localStorage.getItem(STORE.job);
  if (job && !state.job) { state.job = job; pollJob().catch(() => localStorage.removeItem(STORE.job)); }
  await loadMeasurements();
  await loadVerifications();
}
