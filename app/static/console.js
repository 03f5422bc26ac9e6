// The therapist's console: sign-in, the status bar, the e-stop, walking, the viewer and
// the tabs. The panels live in panels.js (worlds, subjects, recordings, safety) and
// blind.js (the blind test). Everything goes through the REST API with the token.

import {
  api, clearFormErrors, currentToken, el, failed, keepToken, numberOrText, setClass, setHidden, setText, setTitle, setToken,
  showFormErrors, showMessage, takeToken,
} from "/lib.js";
import { Panels, percent } from "/panels.js";
import { BlindPanel } from "/blind.js";
import { deriveState, gate } from "/state.js";

const POLL_MS = 500;
const VIEWER_PREF = "exoworlds.viewer";
const TAB_PREF = "exoworlds.tab";

const $ = (id) => document.getElementById(id);

const app = {
  session: null,
  health: null,
  polling: null,
  live: false, // signed in: polling whenever the tab is in view
  timingShown: false, // the degraded-timing warning is in the bar
  offline: false,
  operatorBlind: false,
};

// -- sign-in ----------------------------------------------------------------------------

function showLogin(reason) {
  $("main").hidden = true;
  $("sign-out").hidden = true;
  $("login").hidden = false;
  $("login-err").textContent = reason || "";
  $("login-token").focus();
}

async function signIn(token) {
  setToken(token, (error) => {
    keepToken(null);
    stopPolling();
    showLogin(`The server refused the token: ${error.detail}`);
  });
  try {
    app.session = await api("GET", "/api/session");
  } catch (error) {
    if (error.status !== 401) showLogin(`Cannot sign in: ${error.detail}`);
    return false;
  }
  keepToken(token);
  $("login").hidden = true;
  $("main").hidden = false;
  $("sign-out").hidden = false;
  return true;
}

$("login-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const token = $("login-token").value.trim();
  if (!token) {
    $("login-err").textContent = "Enter the token first.";
    return;
  }
  if (await signIn(token)) start();
});

// -- status bar --------------------------------------------------------------------------

function stateChip(node, state) {
  setText(node, state.words);
  setClass(node, `v chip tone-${state.tone} state-${state.key}`);
  setTitle(node, state.cause ? `${state.cause}. ${state.next}` : state.next);
}

function clockTime(seconds) {
  const s = Math.floor(seconds);
  const h = Math.floor(s / 3600);
  const mmss = `${String(Math.floor((s % 3600) / 60)).padStart(2, "0")}:${String(s % 60).padStart(2, "0")}`;
  return h ? `${h}:${mmss}` : mmss;
}

function renderWalk(session) {
  const dose = session.dose;
  setText($("ws-time"), clockTime(dose.walking_time_s));
  setText($("ws-strides"), String(dose.strides));
  setText($("ws-distance"), `${dose.distance_m.toFixed(0)} m`);
  const [hip, knee] = session.tracking_error_deg;
  setText($("ws-tracking"), hip === null ? (session.operator_blind ? "withheld (operator blind)" : "–")
    : `${hip.toFixed(1)}° / ${knee.toFixed(1)}°`);
  const walked = `${clockTime(dose.walking_time_s)} · ${dose.strides} ${dose.strides === 1 ? "stride" : "strides"}`;
  setText($("st-walking"), walked);
  setTitle($("st-walking"), walked); // in full where the bar cuts it
}

/** Degraded loop timing beside the state, in amber: a warning, not a stop (the chip keeps
 * saying what the rig does). Nothing is shown while the timing is good. */
function renderTiming(timing) {
  const wrap = $("st-timing-wrap");
  setHidden(wrap, timing === null);
  if (timing === null) {
    app.timingShown = false;
    return;
  }
  setText($("st-timing"), timing.figures);
  setText($("st-timing-hint"), timing.hint);
  const lasting = timing.sinceS === null ? "" : ` for ${Math.round(timing.sinceS)} s`;
  setTitle(wrap, `${timing.words}${lasting}: ${timing.figures} (of the ticks in the last 10 s, more than 1 ms late). `
    + `${timing.hint ? `${timing.hint}. ` : ""}A warning: the rig keeps running.`);
  // Said once as it begins (a screen reader hears it), not at every poll.
  if (!app.timingShown) $("st-announce").textContent = `${timing.words}: ${timing.figures}. ${timing.hint}`;
  app.timingShown = true;
}

/** When a calibration was made: its time today ("14:03"), else its date. */
function calibratedWhen(iso) {
  const date = new Date(iso);
  const two = (n) => String(n).padStart(2, "0");
  return date.toDateString() === new Date().toDateString()
    ? `${two(date.getHours())}:${two(date.getMinutes())}`
    : `${date.getFullYear()}-${two(date.getMonth() + 1)}-${two(date.getDate())}`;
}

/** Who is on the rig and which estimate of the leg the controller uses; "Calibrating"
 * while the routine runs. */
function renderRig(session) {
  const rig = session.subject_on_rig;
  const node = $("st-rig");
  // Who, in bold, then the estimate: "S01, calibrated 14:03".
  const [who, what] = session.calibrating ? ["Calibrating", ` ${rig.code ?? ""}`]
    : rig.subject_id === null ? ["no subject", " (paper's mean subject)"]
    : rig.calibration_id === null ? [`${rig.code},`, " anthropometric estimate"]
    : [`${rig.code},`, ` calibrated ${calibratedWhen(rig.calibrated_at)}`];
  if (node.dataset.shown !== `${who}|${what}`) { // rebuilt only when it changes
    node.replaceChildren(el("strong", {}, who), what);
    node.dataset.shown = `${who}|${what}`;
  }
  setTitle(node, session.calibrating
    ? `the robot is calibrating ${rig.code}'s leg; follow it on the subject's page (Stop or the e-stop ends it)`
    : rig.subject_id === null ? "the leg is the paper's mean subject (70.2 kg, 1.746 m)"
    : rig.calibration_id === null ? `the controller uses the anthropometric estimate of ${rig.code}'s leg${rig.stale ? `: ${rig.stale}` : ""}`
    : `the controller uses calibration #${rig.calibration_id} of ${rig.code}, made ${new Date(rig.calibrated_at).toLocaleString()}`);
  node.classList.toggle("warn", Boolean(rig.stale) || session.calibrating);
}

function renderStatus() {
  const { health, session } = app;
  const rate = $("st-rate");
  const lag = $("st-lag");
  const state = deriveState(health, session, app.offline);
  app.state = state;
  if (health) {
    const rigDown = !health.rig.alive;
    // A stop is said in full under the bar: what happened, in plain words, and what next.
    const banner = $("rig-banner");
    setHidden(banner, !["rig_down", "fault", "estop"].includes(state.key));
    setText(banner, rigDown
      ? `The rig process has stopped (${health.rig.exit}). Its drives are off: no torque reaches the leg. Press “Reset” to start a fresh rig.`
      : `${state.words}: ${state.cause}. ${health.safety.ramping ? "The torque ramps to zero. " : "No torque reaches the leg. "}${state.next}`);
    setText(rate, rigDown ? "stopped" : `${health.loop.rate_hz.toFixed(0)} Hz`);
    rate.classList.toggle("bad", rigDown || health.loop.rate_hz < 0.98 * health.loop.target_rate_hz);
    setText(lag, `${health.loop.sim_lag_ms.toFixed(1)} ms`);
    lag.classList.toggle("bad", health.loop.sim_lag_ms > 10);
    // Several rigs may share one database: this console drives only its own rig's sessions.
    setText($("st-rig-id"), health.rig_id ?? "–");
    setTitle($("st-rig-id-wrap"), health.rig_id
      ? `This console drives rig ${health.rig_id}. Blind sessions of other rigs on the same database are listed read-only.`
      : "");
  }
  stateChip($("st-safety"), state);
  renderTiming(state.timing);
  if (app.announcedState !== undefined && app.announcedState !== state.key) {
    // Polled changes (a fault the server found) are read out, not only coloured.
    $("st-announce").textContent = `${state.words}${state.cause ? `: ${state.cause}` : ""}`;
  }
  app.announcedState = state.key;
  gate($("walk-start"), state.why.start);
  gate($("walk-stop"), state.why.stop);
  gate($("reset"), state.why.reset);
  gate($("settings-apply"), state.why.settings);
  // Signing out hides the console (the e-stop stays, above the sign-in): only at rest.
  gate($("sign-out"), ["idle", "offline", "rig_down"].includes(state.key) ? null
    : "stop the walk first (the drives are on); the e-stop stays in reach");
  $("reset").classList.toggle("attention", state.why.reset === null);
  $("walk-start").classList.toggle("primary", state.why.start === null);
  if (session) {
    const world = session.environment;
    const dose = session.intensity;
    setText($("st-world"), session.operator_blind
      ? "hidden · operator blind"
      : session.blinded ? "hidden" : world ? `${world.name} · ${percent(dose.value)}` : "–");
    setTitle($("st-world"), session.operator_blind
      ? "an operator-blind session runs: the world, the torques and the angles are not shown"
      : session.blinded ? "a blinded trial is on: the world is not shown"
      : world ? `${world.name} at intensity ${percent(dose.value)}${dose.requested === "auto" ? " (auto)" : ""}; at most ${percent(dose.a_max)} at ${session.settings.walking_speed_m_s.toFixed(2)} m/s` : "");
    renderWalk(session);
    renderRig(session);
    describeSettings();
    const extra = [];
    if (session.subject_on_rig.stale) extra.push(`${session.subject_on_rig.code}'s calibration: ${session.subject_on_rig.stale}`);
    if (["fault", "estop", "rig_down"].includes(state.key)) {
      extra.push(`${state.words}: ${state.cause}. ${state.next}`);
    }
    if (state.trial === "presenting") {
      const left = session.blind.trial_ends_in_s;
      extra.push(`Blind trial ${session.blind.trial_n + 1} · ${Math.ceil(left)} s left`);
    } else if (state.trial === "awaiting") {
      extra.push(`Blind trial ${session.blind.trial_n + 1} · awaiting the answer`);
    }
    if (session.render_limited) {
      extra.push("Beyond the actuators: capped");
    }
    if (session.recording_id !== null) extra.push(`● Recording #${session.recording_id}`);
    setText($("st-extra"), extra.join(" · "));
    setTitle($("st-extra"), extra.join("\n"));
    setHidden($("st-extra-wrap"), extra.length === 0);
    $("st-extra-wrap").classList.toggle("bad", state.tone === "bad");
  }
  applyOperatorBlind(Boolean(session?.operator_blind));
  panels.update(app);
  blind.update(app);
}

/** An operator-blind session hides the 3D view and the worlds' panel for its whole run:
 * the operator sees the walk and the safety state, never what is rendered. */
function applyOperatorBlind(on) {
  if (on === app.operatorBlind) return;
  app.operatorBlind = on;
  document.body.classList.toggle("operator-blind", on);
  for (const id of ["world-cards", "intensity-form", "custom-world"]) $(id).hidden = on;
  if (viewer.url) $("viewer-toggle").disabled = on; // without a viewer it stays off
  $("viewer-toggle").title = on ? "Not now: an operator-blind session hides the 3D view until it ends" : "";
  if (on) {
    $("viewer-toggle").textContent = "Show 3D view";
    $("viewer").hidden = true;
    $("viewer").removeAttribute("src");
    $("viewer-note").hidden = false;
    $("viewer-note").textContent = "Operator blind: the 3D view is hidden until the blind session ends.";
  } else if (viewer.url) {
    showViewer(localStorage.getItem(VIEWER_PREF) !== "off");
  }
}

async function poll() {
  const [health, session] = await Promise.allSettled([api("GET", "/api/health"), api("GET", "/api/session")]);
  if (health.status === "rejected" || session.status === "rejected") {
    const error = health.reason || session.reason;
    if (error.status === 401) return;
    if (!app.offline) failed("Reading the status", error);
    app.offline = true;
    $("st-rate").textContent = "offline";
    $("st-rate").classList.add("bad");
    app.state = deriveState(null, null, true);
    stateChip($("st-safety"), app.state);
    renderTiming(null); // unknown while offline
    return;
  }
  // An answer that arrives once the tab is out of view is shown to no one: the tab's
  // return polls afresh.
  if (document.hidden) return;
  if (app.offline) showMessage("The server answers again.", "info");
  app.offline = false;
  app.health = health.value;
  app.session = session.value;
  renderStatus();
}

/** Poll the status while signed in and in view: a hidden tab (another tab in front, the
 * window minimised) is read by no one, and what the browser spends on it is CPU the rig
 * may share. Back in view it polls at once. */
function startPolling() {
  stopPolling();
  app.live = true;
  if (document.hidden) return; // the tab's return starts it
  poll();
  app.polling = setInterval(poll, POLL_MS);
}

function stopPolling() {
  app.live = false;
  clearInterval(app.polling);
  app.polling = null;
}

function pausePolling() {
  clearInterval(app.polling);
  app.polling = null;
}

// -- e-stop --------------------------------------------------------------------------------

async function estop(cause) {
  try {
    await api("POST", "/api/estop", { cause });
    showMessage("E-stop engaged: the torque ramps to zero. Reset when the subject is safe.", "warn");
  } catch (error) {
    failed("The e-stop request", error, "E-STOP NOT CONFIRMED: use the hardware stop now");
  }
  poll();
}

$("estop").addEventListener("click", () => estop("operator: console e-stop button"));
// Escape stops the robot from anywhere in the page, even while typing in a field. An open
// drop-down list swallows the key press and lets only its release through, so a release
// that followed no press stops too.
let escapePressed = false;
// It works whenever the page holds a token, signed in or not: signing out never takes
// the stop away.
document.addEventListener("keydown", (event) => {
  if (event.key !== "Escape" || !currentToken()) return;
  event.preventDefault();
  if (!event.repeat) estop("operator: Escape key");
  escapePressed = true;
});
document.addEventListener("keyup", (event) => {
  if (event.key !== "Escape" || !currentToken()) return;
  if (!escapePressed) estop("operator: Escape key");
  escapePressed = false;
});

$("reset").addEventListener("click", async () => {
  try {
    await api("POST", "/api/estop/reset");
    // Say it is clear only if that holds: a cause still present (a sensor that still
    // reads no number) faults the rig again within a tick or two.
    await new Promise((resolve) => setTimeout(resolve, 1000));
    const [health, session] = await Promise.all([api("GET", "/api/health"), api("GET", "/api/session")]);
    const state = deriveState(health, session);
    if (state.key === "idle") {
      showMessage("Reset done: the drives are off and the robot is ready. Start walking when the subject is.", "info", "reset");
    } else {
      showMessage(`Reset, but the robot is in ${state.words} again: ${state.cause}. ${state.next}`, "error", "reset");
    }
  } catch (error) {
    failed("Reset", error, "", "reset");
  }
  poll();
});

// -- walking --------------------------------------------------------------------------------

$("walk-start").addEventListener("click", async () => {
  try {
    app.session = await api("POST", "/api/session/start");
  } catch (error) {
    failed("Starting to walk", error, app.state?.why.start ?? "");
  }
  poll();
});

$("walk-stop").addEventListener("click", async () => {
  try {
    app.session = await api("POST", "/api/session/stop");
  } catch (error) {
    failed("Stopping", error);
  }
  poll();
});

function fillSettings(settings) {
  $("set-speed").value = settings.walking_speed_m_s.toFixed(2);
  $("set-bws").value = settings.body_weight_support.toFixed(2);
  describeSettings();
}

function describeSettings() {
  const speed = numberOrText($("set-speed").value);
  const bws = numberOrText($("set-bws").value);
  // A typed value that is not applied yet says so: the robot still walks at the old one.
  const applied = app.session?.settings;
  const pending = [];
  if (applied && typeof speed === "number" && Math.abs(speed - applied.walking_speed_m_s) > 0.005) {
    pending.push(`speed ${speed} m/s (now ${applied.walking_speed_m_s.toFixed(2)})`);
  }
  if (applied && typeof bws === "number" && Math.abs(bws - applied.body_weight_support) > 0.005) {
    pending.push(`support ${bws} (now ${applied.body_weight_support.toFixed(2)})`);
  }
  setHidden($("settings-pending"), pending.length === 0);
  setText($("settings-pending"), pending.length ? `Not applied yet: ${pending.join(", ")}. Press Apply.` : "");
  setText($("set-speed-hint"), Number.isFinite(speed) ? `0.3–1.5 · ${(speed * 3.6).toFixed(1)} km/h` : "0.3–1.5");
  const inRange = Number.isFinite(bws) && bws >= 0.85 && bws <= 1;
  setText($("set-bws-hint"), inRange ? `0.85–1 · ${(bws * 100).toFixed(0)} % carried` : "0.85–1");
}

$("set-speed").addEventListener("input", describeSettings);
$("set-bws").addEventListener("input", describeSettings);
$("settings-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const form = event.currentTarget;
  clearFormErrors(form);
  const body = {};
  for (const name of ["walking_speed_m_s", "body_weight_support"]) {
    const value = numberOrText(form.elements[name].value);
    if (value !== undefined) body[name] = value;
  }
  try {
    app.session = await api("PUT", "/api/session/settings", body);
    fillSettings(app.session.settings);
    showMessage("Walking settings applied.", "info");
    if (app.session.notice) showMessage(app.session.notice, "warn");
  } catch (error) {
    showFormErrors(form, error, "Applying the walking settings");
  }
});

// -- the 3D viewer ------------------------------------------------------------------------

const viewer = { url: null };

function showViewer(on) {
  const frame = $("viewer");
  const note = $("viewer-note");
  const toggle = $("viewer-toggle");
  localStorage.setItem(VIEWER_PREF, on ? "on" : "off");
  toggle.setAttribute("aria-pressed", String(on));
  toggle.textContent = on ? "Hide 3D view" : "Show 3D view";
  if (!viewer.url) {
    frame.hidden = true;
    return;
  }
  // A hidden viewer is unloaded, not just covered: it costs the browser nothing.
  frame.hidden = !on;
  note.hidden = on;
  note.textContent = "The 3D view is hidden.";
  loadViewerPage(on);
}

/** The viewer's page loaded in its frame only while it is shown and the tab is in view:
 * unloaded, it neither receives the scene nor draws it. */
function loadViewerPage(shown) {
  const frame = $("viewer");
  const load = shown && viewer.url !== null && !document.hidden;
  if (load && frame.getAttribute("src") !== viewer.url) frame.src = viewer.url;
  if (!load && frame.hasAttribute("src")) frame.removeAttribute("src");
}

async function loadViewer() {
  try {
    const info = await api("GET", "/api/viewer");
    if (!info.enabled) {
      $("viewer-note").textContent = "The 3D viewer is off (the server was started with --no-viewer).";
      $("viewer-toggle").disabled = true;
      $("viewer-toggle").textContent = "3D view off";
      $("viewer-toggle").setAttribute("aria-pressed", "false");
      return;
    }
    // Served by this server behind the token; viser's page is told where its socket is.
    const token = encodeURIComponent(currentToken());
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const socket = `${scheme}://${location.host}/viewer/ws?token=${token}`;
    viewer.url = `${info.url}?token=${token}&websocket=${encodeURIComponent(socket)}`;
    if (!app.operatorBlind) showViewer(localStorage.getItem(VIEWER_PREF) !== "off");
  } catch (error) {
    $("viewer-note").textContent = `The 3D viewer is not available: ${error.detail}`;
  }
}

$("viewer-toggle").addEventListener("click", () => showViewer($("viewer-toggle").getAttribute("aria-pressed") !== "true"));

// Keys pressed inside the viewer (its own document) never reach this page, so Escape would
// not stop the robot there. The viewer is driven by the pointer, which needs no focus:
// focus that lands in it comes straight back.
window.addEventListener("blur", () => {
  setTimeout(() => {
    if (document.activeElement === $("viewer")) $("estop").focus();
  }, 0);
});

// A tab out of view costs nothing: no status polls, no 3D view (its page is unloaded and
// reloaded on return, where the operator left it), no blind-session polls.
document.addEventListener("visibilitychange", () => {
  const shown = !app.operatorBlind && $("viewer-toggle").getAttribute("aria-pressed") === "true";
  if (document.hidden) {
    pausePolling();
    loadViewerPage(false);
    return;
  }
  if (app.live && app.polling === null) startPolling();
  loadViewerPage(shown);
  blind.resume();
});

$("subject-open").addEventListener("click", () => {
  // The token travels in the fragment, which is never sent to a server or logged.
  window.open(`/subject#token=${encodeURIComponent(currentToken())}`, "exoworlds-subject");
});

// -- tabs ------------------------------------------------------------------------------------

const tabs = [...document.querySelectorAll('[role="tab"]')];

function selectTab(tab, focus) {
  for (const other of tabs) {
    const selected = other === tab;
    other.setAttribute("aria-selected", String(selected));
    other.tabIndex = selected ? 0 : -1;
    $(other.getAttribute("aria-controls")).hidden = !selected;
  }
  sessionStorage.setItem(TAB_PREF, tab.id);
  if (focus) tab.focus();
  panels.shown(tab.id);
  if (tab.id === "tab-blind") blind.shown();
}

for (const tab of tabs) {
  tab.addEventListener("click", () => selectTab(tab, false));
  tab.addEventListener("keydown", (event) => {
    const i = tabs.indexOf(tab);
    const next = { ArrowRight: i + 1, ArrowLeft: i - 1, Home: 0, End: tabs.length - 1 }[event.key];
    if (next === undefined) return;
    event.preventDefault();
    selectTab(tabs[(next + tabs.length) % tabs.length], true);
  });
}

// -- start -----------------------------------------------------------------------------------

const panels = new Panels();
const blind = new BlindPanel(panels);

async function start() {
  fillSettings(app.session.settings);
  selectTab($(sessionStorage.getItem(TAB_PREF)) || tabs[0], false);
  startPolling();
  await Promise.all([loadViewer(), panels.load(), blind.load(app.session)]);
}

$("sign-out").addEventListener("click", () => {
  keepToken(null);
  stopPolling();
  showLogin("Signed out.");
});

(async () => {
  const token = takeToken();
  if (!token) {
    showLogin("");
    return;
  }
  if (await signIn(token)) start();
})();
