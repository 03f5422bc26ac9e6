// The subject page (/subjects/{id}): the record with its edit form and audit trail, the
// blind sessions (a finished one's PDF report), their results pooled (Table III and the
// confusion matrix), the recordings (CSV), and the calibrations: the routine started and
// followed here (GET /api/calibration), its outcome, the stored fits and which one the
// controller uses, and the subject put on the rig. The record comes from
// GET /api/subjects/{id}/history, the rig's state from GET /api/session, with the token
// from the console's link (#token=) or typed in.

import {
  api, clearFormErrors, currentToken, el, failed, keepToken, numberOrText, renderHeatMap, setToken, showFormErrors, showMessage, takeToken,
} from "/lib.js";
import { filenameOf } from "/reports.js";
import { gate } from "/state.js";

const $ = (id) => document.getElementById(id);

const FIELD_NAMES = { code: "Code", body_mass_kg: "Body mass", height_m: "Height", notes: "Notes" };
const UNITS = { body_mass_kg: "kg", height_m: "m" };
const HIDDEN = "hidden (blinded trial)";

const page = {
  id: subjectId(), history: null, names: {},
  session: null, // the latest GET /api/session (null: not read yet, or unreachable)
  status: null, // the latest GET /api/calibration
  watching: false, // following a run of this subject's: its outcome is shown when it ends
  polling: null,
  following: false, // the rig is followed (after sign-in), whenever the tab is in view
  open: new Set(), // the stored calibrations expanded (kept over a reload)
};

/** The subject's id from /subjects/{id} (or ?id= when the page is opened as a file). */
function subjectId() {
  const match = window.location.pathname.match(/^\/subjects\/(\d+)\/?$/);
  const given = match ? match[1] : new URLSearchParams(window.location.search).get("id");
  return given && /^\d+$/.test(given) ? Number(given) : null;
}

// -- formatting ---------------------------------------------------------------------------

/** Local date and time, year first (unambiguous in any clinic): "2025-03-14 09:05". */
function when(iso) {
  if (!iso) return "–";
  const date = new Date(iso);
  if (Number.isNaN(date.getTime())) return iso;
  const two = (n) => String(n).padStart(2, "0");
  return `${date.getFullYear()}-${two(date.getMonth() + 1)}-${two(date.getDate())} ` +
    `${two(date.getHours())}:${two(date.getMinutes())}`;
}

/** A stored number as typed, without binary noise: 72.5, 1.746. */
function plain(value) {
  return Number.isFinite(value) ? String(Number(value.toPrecision(12))) : "–";
}

/** An audit trail's value (text as stored) with its field's unit. */
function shownValue(field, text) {
  if (field === "notes") return text === "" ? "(empty)" : text;
  return UNITS[field] ? `${text} ${UNITS[field]}` : text;
}

function percent(x) {
  if (x === null || x === undefined) return "–";
  const p = 100 * x;
  return `${p === 0 || p >= 10 ? p.toFixed(0) : p.toFixed(1)}\u00a0%`;
}

function worldName(slug) {
  return page.names[slug] ?? slug.replaceAll("_", " ");
}

/** Masses and heights are far below 1000, so a comma in them is a decimal comma
 * ("72,5 kg", "1,746 m"), never a thousands separator. */
function measured(text) {
  const trimmed = text.trim();
  const value = numberOrText(/^[+-]?\d+,\d+$/.test(trimmed) ? trimmed.replace(",", ".") : trimmed);
  return value === undefined ? "" : value; // empty: the API says what is allowed
}

function emptyRow(columns, text) {
  return el("tr", { class: "empty" }, el("td", { colspan: columns }, text));
}

// -- loading --------------------------------------------------------------------------------

async function loadNames() {
  try {
    for (const env of await api("GET", "/api/environments")) page.names[env.slug] = env.name;
  } catch {
    // The slugs stand in for the names; the history's own error is what matters.
  }
}

/** Load and show the history: "ok", "missing" (no such subject) or "failed". */
async function load() {
  let history;
  try {
    [history] = await Promise.all([api("GET", `/api/subjects/${page.id}/history`), loadNames()]);
  } catch (error) {
    if (error.status === 404) {
      showMissing(`No subject has id ${page.id}. Open a subject from the console's Subjects tab.`);
      return "missing";
    }
    if (error.status === 401) return "failed"; // the sign-in form says so
    if (page.history) failed("Loading the subject", error);
    else showMissing(`Loading the subject failed: ${error.detail}. Reload the page to try again.`);
    return "failed";
  }
  page.history = history;
  render();
  return "ok";
}

function showMissing(text) {
  $("main").hidden = true;
  $("missing").hidden = false;
  $("missing").textContent = text;
}

// -- sign-in ------------------------------------------------------------------------------

function showLogin(reason) {
  $("main").hidden = true;
  $("login").hidden = false;
  $("login-err").textContent = reason || "";
  $("login-token").focus();
}

async function signIn(token) {
  setToken(token, (error) => {
    keepToken(null);
    showLogin(`The server refused the token: ${error.detail}`);
  });
  const outcome = await load();
  if (outcome === "failed") return;
  keepToken(token);
  $("login").hidden = true;
  $("main").hidden = outcome !== "ok";
  if (outcome === "ok") follow();
}

$("login-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const token = $("login-token").value.trim();
  if (!token) {
    $("login-err").textContent = "Enter the token first.";
    return;
  }
  signIn(token);
});

// -- rendering ------------------------------------------------------------------------------

function render() {
  const { subject, changes, sessions, results, recordings, calibrations } = page.history;
  document.title = `${subject.code} · subject · exoworlds`;
  $("top-code").textContent = subject.code;
  $("top-created").textContent = when(subject.created_at);
  $("top-sessions").textContent = String(sessions.length);
  $("top-recordings").textContent = String(recordings.length);
  $("facts-code").textContent = subject.code;
  $("f-code").textContent = subject.code;
  $("f-mass").textContent = `${plain(subject.body_mass_kg)} kg`;
  $("f-height").textContent = `${plain(subject.height_m)} m`;
  $("f-notes").replaceChildren(subject.notes ? subject.notes : el("span", { class: "empty" }, "none"));
  $("f-created").textContent = when(subject.created_at);
  renderChanges(changes);
  renderSessions(sessions);
  renderResults(results);
  renderRecordings(recordings);
  renderCalibrations(calibrations);
}

function renderChanges(changes) {
  const rows = changes.map((c) =>
    el("tr", {}, el("td", { class: "sp-when" }, when(c.changed_at)), el("td", {}, FIELD_NAMES[c.field] ?? c.field),
      el("td", { class: "sp-value" }, `${shownValue(c.field, c.old_value)} → ${shownValue(c.field, c.new_value)}`),
      el("td", {}, c.reason)));
  $("changes-table").tBodies[0].replaceChildren(...(rows.length ? rows : [emptyRow(4, "No changes since the subject was registered.")]));
}

function renderSessions(sessions) {
  const rows = sessions.map((s) => {
    const finished = s.report_url !== null;
    const report = finished
      ? el("button", { type: "button", class: "btn small", "data-session": s.id }, "PDF")
      : el("span", { class: "hint" }, "when it ends");
    if (finished) {
      report.addEventListener("click", () =>
        download(s.report_url, `exoworlds-session-${s.id}-report.pdf`, `Downloading the report of session #${s.id}`));
    }
    const flags = [
      el("span", { class: "sp-flag", title: "the rig that ran it" }, `rig ${s.rig_id}`),
      s.reproducible ? el("span", { class: "sp-flag" }, "reproducible, not blind") : null,
      s.operator_blind ? el("span", { class: "sp-flag" }, "operator blind") : null,
      s.n_interrupted ? el("span", { class: "sp-flag" }, `${s.n_interrupted} interrupted`) : null,
    ];
    return el("tr", {}, el("td", {}, `#${s.id}`), el("td", { class: "sp-when" }, when(s.created_at)),
      el("td", {}, el("span", { class: `sp-status ${s.status}` }, s.status), ...flags),
      el("td", { class: "sp-worlds" }, s.worlds.map(worldName).join(", ")),
      el("td", { class: "num" }, `${s.n_answered} of ${s.n_trials}`),
      el("td", { class: "num" }, s.n_correct === null ? "–" : `${s.n_correct} of ${s.n_answered}`),
      el("td", {}, report));
  });
  $("sessions-table").tBodies[0].replaceChildren(...(rows.length ? rows : [emptyRow(7, "No blind sessions yet.")]));
}

function renderResults(r) {
  const none = r.session_ids.length === 0;
  $("results-body").hidden = none;
  if (none) {
    $("results-summary").textContent = "No finished blind session yet: the pooled results appear here once one ends.";
    return;
  }
  const sessions = r.session_ids.length === 1 ? "1 session" : `${r.session_ids.length} sessions`;
  const correct = r.confusion.matrix.reduce((sum, row, i) => sum + row[i], 0);
  $("results-summary").textContent =
    `${sessions}, ${r.n_trials} answered trials${r.n_unanswered ? ` (${r.n_unanswered} unanswered)` : ""}: ` +
    `accuracy ${percent(r.accuracy)} (${correct} of ${r.n_trials}; chance ${(100 * r.chance).toFixed(1)}\u00a0%), ` +
    `p = ${r.p_value < 1e-4 ? r.p_value.toExponential(1) : r.p_value.toFixed(4)} (exact test against chance), ` +
    `Cohen's κ = ${r.kappa === null ? "–" : r.kappa.toFixed(2)}.` +
    (r.reproducible_sessions.length
      ? ` Not blind: ${r.reproducible_sessions.map((id) => `#${id}`).join(", ")} used a chosen seed.`
      : "");
  const rows = r.labels.map((slug, i) => {
    const n = r.confusion.matrix[i].reduce((a, b) => a + b, 0);
    return el("tr", {}, el("th", { scope: "row" }, worldName(slug)),
      el("td", { class: "num" }, percent(r.success_rate[slug])),
      el("td", { class: "num" }, n ? `${r.confusion.matrix[i][i]} of ${n}` : "none"));
  });
  $("results-table").tBodies[0].replaceChildren(...rows);
  renderHeatMap($("confusion"), r, worldName);
}

function recordedWorld(r) {
  if (r.world_hidden) return el("span", { class: "sp-hidden" }, HIDDEN);
  if (r.world === null) return el("span", { class: "sp-hidden" }, "unknown");
  return `${worldName(r.world)} · ${percent(r.intensity)}`;
}

function renderRecordings(recordings) {
  const rows = recordings.map((r) => {
    const running = r.n_samples === null;
    const button = el("button", {
      type: "button", class: "btn small", disabled: running, title: running ? "stop the recording first" : "",
    }, `CSV #${r.id}`);
    button.addEventListener("click", () =>
      download(r.csv_url, `recording-${r.id}.csv`, `Downloading recording #${r.id}`));
    // The same samples for OpenSim, once stopped: links fetched with the token as the CSV is.
    const opensim = running ? [] : [
      " ", fileLink(r.mot_url, `recording-${r.id}.mot`, r.id, ".mot", "the joint angles (degrees) as an OpenSim motion file"),
      " ", fileLink(r.sto_url, `recording-${r.id}.sto`, r.id, ".sto", "the joint torques (N m) as an OpenSim storage file"),
    ];
    const speed = r.walking_speed_m_s === null ? "–" : r.walking_speed_m_s.toFixed(2);
    const samples = running ? "running" : `${r.n_samples}${r.incomplete ? ` (${r.lost_samples} lost)` : ""}`;
    return el("tr", {}, el("td", {}, `#${r.id}`), el("td", {}, r.label), el("td", { class: "sp-when" }, when(r.started_at)),
      el("td", {}, recordedWorld(r)), el("td", { class: "num" }, speed),
      el("td", { class: "num" }, percent(r.body_weight_support)), el("td", { class: "num" }, samples),
      el("td", {}, button, opensim));
  });
  $("recordings-table").tBodies[0].replaceChildren(...(rows.length ? rows : [emptyRow(8, "No recordings of this subject yet.")]));
}

/** A link to a recording's file that downloads it as the buttons do (with the token). */
function fileLink(path, filename, id, text, title) {
  const link = el("a", { href: path, title }, text);
  link.addEventListener("click", (event) => {
    event.preventDefault();
    download(path, filename, `Downloading recording #${id}`);
  });
  return link;
}

/** A file the API serves (a plain link could not send the token header): fetched, and
 * handed to the browser as a blob. */
async function download(path, filename, what) {
  try {
    const response = await api("GET", path);
    const url = URL.createObjectURL(await response.blob());
    // The server's own file name (with the subject's code), else the one given.
    const link = el("a", { href: url, download: filenameOf(response, filename) });
    document.body.append(link);
    link.click();
    link.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (error) {
    failed(what, error);
  }
}

// -- editing ----------------------------------------------------------------------------------

function openEdit() {
  const { subject } = page.history;
  const form = $("edit-form");
  clearFormErrors(form);
  form.elements.code.value = subject.code;
  form.elements.body_mass_kg.value = plain(subject.body_mass_kg);
  form.elements.height_m.value = plain(subject.height_m);
  form.elements.notes.value = subject.notes;
  form.elements.reason.value = "";
  form.hidden = false;
  $("facts-verb").textContent = "Edit subject";
  $("facts").hidden = true;
  $("edit-open").hidden = true;
  $("edit-open").setAttribute("aria-expanded", "true");
  form.elements.body_mass_kg.focus();
}

function closeEdit() {
  $("edit-form").hidden = true;
  $("facts-verb").textContent = "Subject";
  $("facts").hidden = false;
  $("edit-open").hidden = false;
  $("edit-open").setAttribute("aria-expanded", "false");
  $("edit-open").focus();
}

async function save(event) {
  event.preventDefault();
  const form = event.currentTarget;
  clearFormErrors(form);
  // Every field goes to the server, which checks them all at once and records only
  // those that changed.
  const body = {
    code: form.elements.code.value.trim(),
    body_mass_kg: measured(form.elements.body_mass_kg.value),
    height_m: measured(form.elements.height_m.value),
    notes: form.elements.notes.value,
    reason: form.elements.reason.value.trim(),
  };
  const before = page.history.changes.length;
  $("edit-save").disabled = true;
  try {
    await api("PATCH", `/api/subjects/${page.id}`, body);
  } catch (error) {
    showFormErrors(form, error, "Saving the subject");
    return;
  } finally {
    $("edit-save").disabled = false;
  }
  if ((await load()) !== "ok") return;
  closeEdit();
  const added = page.history.changes.length - before;
  showMessage(
    added
      ? `Saved: ${added} change${added > 1 ? "s" : ""} recorded in the audit trail.`
      : "Nothing changed: every field already had that value.",
    "info",
  );
}

$("edit-open").addEventListener("click", openEdit);
$("edit-cancel").addEventListener("click", closeEdit);
$("edit-form").addEventListener("submit", save);

// -- calibration ------------------------------------------------------------------------------

const FAST_MS = 500; // while a routine runs: its progress
const SLOW_MS = 2000; // otherwise: what the rig does (walking, a blind session, a stop)
const RUNNING = ["running", "identifying"];

// How each of the table's units is shown: mass moments in kg m to 3 decimals, girths in
// mm, friction to 2 decimals.
const SHOWN = {
  "kg m": { unit: "kg m", scale: 1, digits: 3 },
  m: { unit: "mm", scale: 1000, digits: 1 },
  Nm: { unit: "Nm", scale: 1, digits: 2 },
  "Nm s/rad": { unit: "Nm s/rad", scale: 1, digits: 2 },
};

function shownAs(unit) {
  return SHOWN[unit] ?? { unit, scale: 1, digits: 3 };
}

function scaled(value, shown) {
  return Number.isFinite(value) ? (value * shown.scale).toFixed(shown.digits) : "–";
}

/** The change from the anthropometric value, signed: "+1.9 %", "−0.8 %". */
function change(row) {
  const { anthropometric: a, identified: v } = row;
  if (a === null || a === undefined) return { text: "–", title: "the anthropometric estimate has no value for it" };
  if (!Number.isFinite(v)) return { text: "–", title: "" };
  if (Math.abs(a) < 1e-12) return { text: "–", title: "the anthropometric value is 0: no relative change" };
  const p = (100 * (v - a)) / Math.abs(a);
  return { text: `${p < 0 ? "\u2212" : "+"}${Math.abs(p).toFixed(1)}\u00a0%`, title: "" };
}

/** The server's words as a sentence: with a full stop unless they end in one. */
function sentence(text) {
  return /[.!?]$/.test(text) ? text : `${text}.`;
}

function residuals(cal) {
  return `hip ${cal.residual_nm.hip.toFixed(3)}\u00a0Nm, knee ${cal.residual_nm.knee.toFixed(3)}\u00a0Nm`;
}

/** Identified against anthropometric, a row per value the controller uses. */
function calibrationTable(cal) {
  const rows = cal.table.map((row) => {
    const shown = shownAs(row.unit);
    const moved = change(row);
    return el("tr", { "data-parameter": row.parameter },
      el("th", { scope: "row" }, el("code", {}, row.parameter)),
      el("td", {}, row.description),
      el("td", { class: "sp-unit" }, shown.unit),
      el("td", { class: "num" }, row.anthropometric === null ? "–" : scaled(row.anthropometric, shown)),
      el("td", { class: "num" }, scaled(row.identified, shown)),
      el("td", { class: "num" }, row.ci95 === null ? "–" : `±\u00a0${scaled(row.ci95, shown)}`),
      el("td", { class: "num", title: moved.title || undefined }, moved.text));
  });
  return el("table", { class: "table compact sp-cal-table" },
    el("caption", {}, `Calibration #${cal.id}: identified against the anthropometric estimate`),
    el("thead", {}, el("tr", {},
      el("th", { scope: "col" }, "Value"), el("th", { scope: "col" }, "Description"), el("th", { scope: "col" }, "Unit"),
      el("th", { scope: "col", class: "num" }, "Anthropometric"), el("th", { scope: "col", class: "num" }, "Identified"),
      el("th", { scope: "col", class: "num" }, "95\u00a0% CI"), el("th", { scope: "col", class: "num" }, "Change"))),
    el("tbody", {}, ...rows));
}

function onRig() {
  return page.session?.subject_on_rig ?? null;
}

/** Whether the newest calibration is the one the controller uses for this subject:
 * from the rig while the subject is on it, else by the server's rule (a calibration
 * stands while the record's mass and height are the ones it was made at). */
function inUse(cal) {
  const code = page.history.subject.code;
  const rig = onRig();
  if (rig && rig.subject_id === page.id) {
    if (rig.calibration_id === cal.id) return { used: true, title: `the controller uses it: ${code} is on the rig` };
    return { used: false, title: rig.stale ?? "the controller does not use it" };
  }
  const { body_mass_kg: mass, height_m: height } = page.history.subject;
  if (cal.body_mass_kg !== mass || cal.height_m !== height) {
    return {
      used: false,
      title: `made at ${plain(cal.body_mass_kg)} kg and ${plain(cal.height_m)} m; the record has changed since: calibrate again`,
    };
  }
  return { used: true, title: `used whenever ${code} is on the rig` };
}

function renderCalibrations(calibrations) {
  $("calibrations").textContent = calibrations.length
    ? "Stored calibrations, newest first: the newest is the one the controller uses."
    : "No calibrations recorded yet.";
  const items = calibrations.map((cal, i) => {
    const use = i === 0 ? inUse(cal) : { used: false, title: "replaced by a newer calibration" };
    const mark = i === 0
      ? el("span", { class: `sp-use ${use.used ? "used" : "stale"}`, title: use.title }, use.used ? "in use" : "not in use")
      : el("span", { class: "sp-use old", title: use.title }, "replaced");
    const item = el("details", { class: "sp-cal-item", "data-calibration": cal.id, open: page.open.has(cal.id) },
      el("summary", {},
        el("span", { class: "sp-cal-id" }, `#${cal.id}`), " ",
        el("span", { class: "sp-when" }, when(cal.created_at)), " ", mark,
        el("span", { class: "sp-cal-res" }, `residual ${residuals(cal)}`)),
      i === 0 && !use.used ? el("p", { class: "note warn" }, `Not used: ${use.title}.`) : null,
      el("p", { class: "hint" }, `Made at ${plain(cal.body_mass_kg)} kg and ${plain(cal.height_m)} m; the routine took ` +
        `${cal.duration_s.toFixed(0)} s of robot time; the residual is the fit's RMS over the held postures.`),
      calibrationTable(cal));
    item.addEventListener("toggle", () => {
      if (item.open) page.open.add(cal.id);
      else page.open.delete(cal.id);
    });
    return item;
  });
  $("cal-list").replaceChildren(...items);
  page.listKey = rigKey();
}

/** What of the rig the list's marks depend on. */
function rigKey() {
  const rig = onRig();
  return rig ? `${rig.subject_id}|${rig.calibration_id}|${rig.stale}` : "";
}

function renderRig() {
  const rig = onRig();
  const code = page.history.subject.code;
  const here = rig?.subject_id === page.id;
  let words;
  if (!rig) words = "–";
  else if (rig.subject_id === null) words = "no subject (the paper's mean subject)";
  else {
    const whose = `${rig.code}${here ? " (this subject)" : ""}`;
    words = rig.calibration_id === null
      ? `${whose}, anthropometric estimate`
      : `${whose}, calibrated ${when(rig.calibrated_at)} (#${rig.calibration_id})`;
  }
  const stale = rig?.stale ? ` · ${rig.stale}` : "";
  // Rewritten only when it changes: it is a live region, read out when it does.
  if ($("rig-now").textContent !== `On the rig: ${words}${stale}`) {
    $("rig-now").replaceChildren("On the rig: ", el("strong", {}, words),
      ...(stale ? [el("span", { class: "sp-stale" }, stale)] : []));
  }
  $("rig-put").textContent = here && rig.stale ? `Put ${code} on the rig again` : `Put ${code} on the rig`;
  const s = page.session;
  const why = !s ? "the server cannot be reached"
    : s.calibrating ? "a calibration runs; the subject on the rig stays until it ends"
    : s.blind ? `blind session #${s.blind.session_id} is running; the subject on the rig stays until it ends`
    : s.walking ? "the subject on the rig is walking: stop walking first (on the console)"
    : here && !rig.stale ? `${code} is on the rig already`
    : null;
  gate($("rig-put"), why);
  const shown = why !== null && !(here && !rig.stale);
  $("rig-why").hidden = !shown;
  $("rig-why").textContent = shown ? `Not now: ${why}.` : "";
}

function calibrateWhy() {
  const s = page.session;
  if (!s) return "the server cannot be reached";
  if (s.calibrating) {
    if (page.status?.subject_id === page.id) return "this subject's calibration is running";
    const other = s.subject_on_rig.code;
    return `${other ? `subject ${other}` : "another subject"} is being calibrated; wait for it or abort it on its page`;
  }
  if (s.blind || s.blinded) return `blind session #${s.blind?.session_id ?? ""} is running: calibrate once it is complete or aborted`;
  if (s.walking) return "the subject is walking: stop walking first (on the console)";
  if (s.safety_state === "estop") return "the e-stop is engaged: reset it on the console first";
  if (s.safety_state === "fault") return "the rig is in a fault: clear its cause and reset it on the console first";
  return null;
}

function renderGates() {
  const why = calibrateWhy();
  gate($("cal-start"), why);
  // While its own run is shown the progress says it; any other reason is said in words.
  const shown = why !== null && !page.watching;
  $("cal-why").hidden = !shown;
  $("cal-why").textContent = shown ? `Not now: ${why}.` : "";
  renderRig();
}

function renderRun(status) {
  const running = RUNNING.includes(status.state);
  $("cal-run").hidden = !running;
  if (!running) return;
  const fraction = status.state === "identifying" ? 1 : Math.min(1, Math.max(0, status.progress));
  $("cal-run-code").textContent = page.history.subject.code;
  $("cal-progress").value = fraction;
  $("cal-percent").textContent = `${Math.floor(100 * fraction)}\u00a0%`;
  $("cal-step").textContent = status.step || "starting";
  $("cal-time").textContent = status.duration_s > 0
    ? `${Math.floor(status.elapsed_s)} s of ${Math.round(status.duration_s)} s`
    : "about a minute";
  gate($("cal-abort"), status.state === "running" ? null : "the measurements are done: the fit takes a moment");
}

function renderOutcome(status) {
  const box = $("cal-outcome");
  const code = page.history.subject.code;
  box.hidden = false;
  if (status.state === "done") {
    const cal = status.calibration;
    const rig = onRig();
    box.className = "sp-cal-outcome done";
    box.replaceChildren(...[
      el("p", {}, el("strong", {}, `Calibration #${status.calibration_id} stored: in use from now on`),
        ` whenever ${code} is on the rig${rig?.subject_id === page.id ? ` (${code} is on it now)` : ""}.`),
      cal ? el("p", {}, `RMS fit residual: ${residuals(cal)}.`) : null,
      cal ? calibrationTable(cal) : null,
    ].filter(Boolean));
  } else if (status.state === "refused") {
    box.className = "sp-cal-outcome refused";
    box.replaceChildren(el("div", { class: "note warn", role: "alert" },
      el("p", {}, el("strong", {}, "Calibration refused: "), sentence(status.reason ?? "the fit is not to be used")),
      status.advice ? el("p", {}, el("strong", {}, "What to do: "), sentence(status.advice)) : null,
      el("p", {}, "Nothing was stored: the controller keeps the estimate it had.")));
  } else {
    box.className = "sp-cal-outcome aborted";
    box.replaceChildren(el("div", { class: "note warn" },
      el("p", {}, el("strong", {}, "Calibration aborted: "), sentence(status.reason ?? "it did not finish"), " Nothing was stored.")));
  }
}

async function showStatus(status) {
  page.status = status;
  const mine = status.subject_id === page.id;
  if (mine && RUNNING.includes(status.state)) {
    if (!page.watching) $("cal-outcome").hidden = true;
    page.watching = true;
    renderRun(status);
    return;
  }
  $("cal-run").hidden = true;
  if (!page.watching) return;
  page.watching = false;
  if (!mine) return;
  renderOutcome(status);
  if (status.state === "done") {
    // The stored calibration joins the list, marked by the rig that now uses it.
    try {
      page.session = await api("GET", "/api/session");
    } catch {
      // The next poll reads it.
    }
    await load();
  }
}

/** Poll the rig (and a routine while one runs): fast while one runs, slowly otherwise. */
async function follow() {
  // One chain of polls: a call after a click replaces the one that was waiting.
  page.following = true;
  clearTimeout(page.polling);
  const chain = (page.chain ?? 0) + 1;
  page.chain = chain;
  try {
    page.session = await api("GET", "/api/session");
    if (page.session.calibrating || page.watching || page.status === null) {
      await showStatus(await api("GET", "/api/calibration"));
    }
  } catch (error) {
    if (error.status === 401) { // the sign-in form says so
      page.following = false;
      return;
    }
    page.session = null;
  }
  if (chain !== page.chain) return;
  renderGates();
  if (rigKey() !== page.listKey) renderCalibrations(page.history.calibrations);
  // Out of view nothing is asked; the tab's return follows again at once.
  page.polling = document.hidden ? null : setTimeout(follow, page.watching || page.session?.calibrating ? FAST_MS : SLOW_MS);
}

document.addEventListener("visibilitychange", () => {
  if (document.hidden) {
    clearTimeout(page.polling);
    page.polling = null;
  } else if (page.following) {
    follow();
  }
});

$("cal-start").addEventListener("click", async () => {
  $("cal-start").disabled = true;
  try {
    const status = await api("POST", `/api/subjects/${page.id}/calibration`);
    page.watching = false;
    $("cal-outcome").hidden = true;
    await showStatus(status);
  } catch (error) {
    failed("Starting the calibration", error);
  }
  follow();
});

$("cal-abort").addEventListener("click", async () => {
  $("cal-abort").disabled = true;
  try {
    await showStatus(await api("POST", "/api/calibration/abort"));
  } catch (error) {
    failed("Aborting the calibration", error);
  }
  follow();
});

$("rig-put").addEventListener("click", async () => {
  $("rig-put").disabled = true;
  try {
    const rig = await api("PUT", "/api/rig/subject", { subject_id: page.id });
    showMessage(rig.calibration_id === null
      ? `${rig.code} is on the rig, with the anthropometric estimate of the leg${rig.stale ? ` (${rig.stale})` : ""}; the world is the Earth.`
      : `${rig.code} is on the rig, with calibration #${rig.calibration_id}; the world is the Earth.`, "info", "rig");
  } catch (error) {
    failed(`Putting ${page.history.subject.code} on the rig`, error, "", "rig");
  }
  follow();
});

// -- e-stop -----------------------------------------------------------------------------------

async function estop(cause) {
  try {
    await api("POST", "/api/estop", { cause });
    showMessage("E-stop engaged: the torque ramps to zero. Reset it from the console when the subject is safe.", "warn");
  } catch (error) {
    failed("The e-stop request", error, "E-STOP NOT CONFIRMED: use the hardware stop now");
  }
}

$("estop").addEventListener("click", () => estop("operator: subject page e-stop button"));
// As in the console: Escape stops the robot from anywhere on the page, even in a field.
window.addEventListener("keydown", (event) => {
  if (event.key === "Escape" && !event.repeat && currentToken()) estop("operator: Escape key (subject page)");
}, { capture: true });

// -- start ------------------------------------------------------------------------------------

if (page.id === null) {
  showMissing("This page shows one subject: open it from the console's Subjects tab (/subjects/{id}).");
} else {
  const token = takeToken();
  if (token) signIn(token);
  else showLogin();
}
