// The subject page (/subjects/{id}): the record with its edit form and audit trail, the
// blind sessions (a finished one's PDF report), their results pooled (Table III and the
// confusion matrix), the recordings (CSV), and calibrations (none are recorded yet).
// All of it comes from GET /api/subjects/{id}/history, with the token from the console's
// link (#token=) or typed in.

import {
  api, clearFormErrors, currentToken, el, failed, keepToken, numberOrText, renderHeatMap, setToken, showFormErrors, showMessage, takeToken,
} from "/lib.js";
import { filenameOf } from "/reports.js";

const $ = (id) => document.getElementById(id);

const FIELD_NAMES = { code: "Code", body_mass_kg: "Body mass", height_m: "Height", notes: "Notes" };
const UNITS = { body_mass_kg: "kg", height_m: "m" };
const HIDDEN = "hidden (blinded trial)";

const page = { id: subjectId(), history: null, names: {} };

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
  $("calibrations").textContent = calibrations.length
    ? `${calibrations.length} calibrations are recorded; this page cannot show them yet.`
    : "No calibrations recorded yet.";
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
    const speed = r.walking_speed_m_s === null ? "–" : r.walking_speed_m_s.toFixed(2);
    const samples = running ? "running" : `${r.n_samples}${r.incomplete ? ` (${r.lost_samples} lost)` : ""}`;
    return el("tr", {}, el("td", {}, `#${r.id}`), el("td", {}, r.label), el("td", { class: "sp-when" }, when(r.started_at)),
      el("td", {}, recordedWorld(r)), el("td", { class: "num" }, speed),
      el("td", { class: "num" }, percent(r.body_weight_support)), el("td", { class: "num" }, samples),
      el("td", {}, button));
  });
  $("recordings-table").tBodies[0].replaceChildren(...(rows.length ? rows : [emptyRow(8, "No recordings of this subject yet.")]));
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
