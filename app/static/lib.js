// Shared by the console and the subject display: the token, the REST client, messages,
// DOM building and form error display. Plain ES modules, no build step.

const TOKEN_KEY = "exoworlds.token";

/** The token: from the URL that `exoworlds serve` prints (?token=, or #token= from the
 * console's subject link), else the one kept for this tab. A token found in the URL is
 * moved into sessionStorage and removed from the address bar, so it is neither
 * bookmarked nor left on screen. */
export function takeToken() {
  const url = new URL(window.location.href);
  const hash = new URLSearchParams(url.hash.slice(1));
  const given = url.searchParams.get("token") || hash.get("token");
  if (given) {
    sessionStorage.setItem(TOKEN_KEY, given);
    url.searchParams.delete("token");
    hash.delete("token");
    url.hash = hash.toString();
    history.replaceState(null, "", url.pathname + url.search + url.hash);
  }
  return sessionStorage.getItem(TOKEN_KEY);
}

export function keepToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
}

export class ApiError extends Error {
  constructor(status, detail, errors = null) {
    super(detail);
    this.status = status;
    this.detail = detail;
    this.errors = errors; // a 422's every invalid field: [{ field, message }]
  }
}

let token = null;
let onUnauthorised = () => {};

export function setToken(value, whenRefused) {
  token = value;
  if (whenRefused) onUnauthorised = whenRefused;
}

export function currentToken() {
  return token;
}

async function errorOf(response) {
  try {
    const body = await response.json();
    const detail = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail ?? body);
    return new ApiError(response.status, detail, Array.isArray(body.errors) ? body.errors : null);
  } catch {
    return new ApiError(response.status, `${response.status} ${response.statusText}`);
  }
}

/** One REST call. Resolves to the JSON body (or the Response for non-JSON bodies);
 * rejects with an ApiError whose detail is the server's own words. */
export async function api(method, path, body) {
  const headers = { Authorization: `Bearer ${token}` };
  const init = { method, headers };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch {
    throw new ApiError(0, "the server cannot be reached (is `exoworlds serve` running?)");
  }
  if (!response.ok) {
    const error = await errorOf(response);
    if (response.status === 401) onUnauthorised(error);
    throw error;
  }
  if (response.status === 204) return null;
  const type = response.headers.get("content-type") || "";
  return type.includes("application/json") ? response.json() : response;
}

// -- messages ---------------------------------------------------------------------------

const MESSAGE_MS = { error: 15000, warn: 12000, info: 6000 };

/** Show `text` in the message area; errors stay longer. Returns the element.
 * One notice per kind: a new one replaces the last of its kind, and the same text again
 * counts up ("×3") instead of stacking over the 3D view. */
export function showMessage(text, kind = "error", topic = kind) {
  const area = document.getElementById("messages");
  if (!area) return null;
  // A topic (an action's outcome) replaces its last word whatever its kind: "Reset
  // done" never stands beside the "Reset failed" it followed.
  const previous = area.querySelector(`.message[data-topic="${CSS.escape(topic)}"]`);
  const repeats = previous && previous.dataset.text === text ? Number(previous.dataset.count) + 1 : 1;
  previous?.remove();
  // Errors interrupt a screen reader; routine notices wait their turn.
  const box = el("div", { class: `message ${kind}`, role: kind === "error" ? "alert" : "status" },
    el("p", {}, text, repeats > 1 ? el("span", { class: "count" }, ` ×${repeats}`) : null));
  box.dataset.text = text;
  box.dataset.topic = topic;
  box.dataset.count = String(repeats);
  const close = el("button", { type: "button", "aria-label": "Dismiss message" }, "×");
  close.addEventListener("click", () => box.remove());
  box.append(close);
  area.prepend(box);
  setTimeout(() => box.remove(), MESSAGE_MS[kind] ?? MESSAGE_MS.error);
  return box;
}

/** "Switching the world failed: <the server's detail>", then what to do, if known. */
export function failed(what, error, hint = "", topic = "error") {
  const detail = error instanceof ApiError ? error.detail : String(error);
  const code = error instanceof ApiError && error.status ? ` (HTTP ${error.status})` : "";
  return showMessage(`${what} failed${code}: ${detail}${hint ? `. ${hint}` : ""}`, "error", topic);
}

// -- DOM --------------------------------------------------------------------------------

// The status is drawn again at every poll, twice a second. A write of what a node already
// shows still costs the page a style and layout pass (most of what an open console
// costs), so what is drawn at every poll goes through these, which write only a change.

export function setText(node, text) {
  if (node.textContent !== text) node.textContent = text;
}

export function setTitle(node, title) {
  if (node.title !== title) node.title = title;
}

export function setHidden(node, hidden) {
  if (node.hidden !== hidden) node.hidden = hidden;
}

export function setClass(node, name) {
  if (node.className !== name) node.className = name;
}

/** createElement with attributes and children (strings become text, never HTML). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "style" && typeof value === "object") {
      for (const [prop, v] of Object.entries(value)) node.style.setProperty(prop, v);
    } else {
      node.setAttribute(key, value === true ? "" : String(value));
    }
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

export function fmt(value, digits = 2) {
  if (value === null || value === undefined || !Number.isFinite(value)) return "–";
  const magnitude = Math.abs(value);
  if (magnitude !== 0 && (magnitude < 1e-2 || magnitude >= 1e5)) return value.toExponential(digits);
  return value.toFixed(digits);
}

/** Three significant digits, in exponent form outside 0.01-99999 (viscosities span 1e-4
 * to 1e5 Pa s). */
export function sig(value) {
  if (value === null || value === undefined || !Number.isFinite(value)) return "–";
  const magnitude = Math.abs(value);
  if (magnitude !== 0 && (magnitude < 1e-2 || magnitude >= 1e5)) return value.toExponential(2);
  return magnitude >= 100 ? value.toFixed(0) : value.toPrecision(3);
}

export function clock(iso) {
  if (!iso) return "–";
  const date = new Date(iso);
  if (Number.isNaN(date.getTime())) return iso;
  return date.toLocaleTimeString(undefined, { hour: "2-digit", minute: "2-digit", second: "2-digit", hourCycle: "h23" });
}

/** Draw a confusion matrix (rows: true world, columns: the answer) into `table` as a
 * heat map: darker cells hold more trials, the diagonal is outlined; `name` gives a
 * world's display name. The console's results and the subject page share it. */
export function renderHeatMap(table, r, name) {
  const matrix = r.confusion.matrix;
  const max = Math.max(1, ...matrix.flat());
  table.tHead.replaceChildren(
    el("tr", {}, el("td", {}), ...r.labels.map((slug) => el("th", { scope: "col" }, el("span", {}, name(slug))))),
  );
  const rows = r.labels.map((truth, i) =>
    el("tr", {}, el("th", { scope: "row" }, name(truth)), ...matrix[i].map((count, j) => {
      const heat = count / max;
      const label = `true ${name(truth)}, answered ${name(r.labels[j])}: ${count}`;
      return el("td", {
        class: i === j ? "diag" : undefined,
        style: { "--heat": heat.toFixed(3), "--heat-text": heat > 0.55 ? "#fff" : "#1b2330" },
        title: label,
        "aria-label": label,
      }, count ? String(count) : "");
    })));
  table.tBodies[0].replaceChildren(...rows);
}

// -- forms ------------------------------------------------------------------------------

const LOCALE_DECIMAL = new Intl.NumberFormat().formatToParts(1.5).find((p) => p.type === "decimal")?.value ?? ".";

/** A typed value as the API should judge it: a number when it reads as one, else the
 * text itself (so the API's own message explains what is wrong), or undefined if empty.
 * A decimal comma ("72,5") reads as a number: where the locale writes one, and anywhere
 * it cannot be a thousands separator (not followed by exactly three digits). */
export function numberOrText(text) {
  let trimmed = text.trim();
  if (trimmed === "") return undefined;
  const comma = /^[+-]?\d+,\d+$/.test(trimmed);
  if (comma && (LOCALE_DECIMAL === "," || !/,\d{3}$/.test(trimmed))) trimmed = trimmed.replace(",", ".");
  const number = Number(trimmed);
  return Number.isFinite(number) ? number : trimmed;
}

export function clearFormErrors(form) {
  for (const input of form.querySelectorAll("[aria-invalid]")) input.removeAttribute("aria-invalid");
  for (const span of form.querySelectorAll(".field-error, .form-error")) span.textContent = "";
}

/** Put the API's validation messages ("field: message; field: message") beside the
 * fields they name; anything else goes to the form's own error line. */
export function showFormErrors(form, error, what) {
  clearFormErrors(form);
  const general = form.querySelector(".form-error");
  const detail = error instanceof ApiError ? error.detail : String(error);
  const invalid = error instanceof ApiError && error.status === 422;
  // Every invalid field of the request, as the API lists them (one 422 names them all).
  const items = invalid && error.errors
    ? error.errors
    : (invalid ? detail.split("; ") : [detail]).map((part) => {
      const colon = part.indexOf(":");
      return colon < 0 ? { field: "", message: part } : { field: part.slice(0, colon).trim(), message: part.slice(colon + 1).trim() };
    });
  const leftover = [];
  let placed = 0;
  for (const { field, message } of items) {
    const name = field.split(".").pop();
    const input = name && form.querySelector(`[name="${CSS.escape(name)}"]`);
    const span = input && document.getElementById(`${input.id}-err`);
    if (invalid && span) {
      input.setAttribute("aria-invalid", "true");
      span.textContent = span.textContent ? `${span.textContent}; ${message}` : message;
      placed += 1;
    } else {
      leftover.push(field ? `${field}: ${message}` : message);
    }
  }
  if (leftover.length && general) general.textContent = leftover.join("; ");
  if (!placed) failed(what, error);
}
