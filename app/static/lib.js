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
  constructor(status, detail) {
    super(detail);
    this.status = status;
    this.detail = detail;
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

async function detailOf(response) {
  try {
    const body = await response.json();
    if (typeof body.detail === "string") return body.detail;
    return JSON.stringify(body.detail ?? body);
  } catch {
    return `${response.status} ${response.statusText}`;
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
    const error = new ApiError(response.status, await detailOf(response));
    if (response.status === 401) onUnauthorised(error);
    throw error;
  }
  if (response.status === 204) return null;
  const type = response.headers.get("content-type") || "";
  return type.includes("application/json") ? response.json() : response;
}

// -- messages ---------------------------------------------------------------------------

const MESSAGE_MS = { error: 15000, warn: 12000, info: 6000 };
const MAX_MESSAGES = 3;

/** Show `text` in the message area; errors stay longer. Returns the element. */
export function showMessage(text, kind = "error") {
  const area = document.getElementById("messages");
  if (!area) return null;
  // Errors interrupt a screen reader; routine notices wait their turn.
  const box = el("div", { class: `message ${kind}`, role: kind === "error" ? "alert" : "status" }, el("p", {}, text));
  const close = el("button", { type: "button", "aria-label": "Dismiss message" }, "×");
  close.addEventListener("click", () => box.remove());
  box.append(close);
  area.prepend(box);
  while (area.children.length > MAX_MESSAGES) area.lastElementChild.remove();
  setTimeout(() => box.remove(), MESSAGE_MS[kind] ?? MESSAGE_MS.error);
  return box;
}

/** "Switching the world failed: <the server's detail>", then what to do, if known. */
export function failed(what, error, hint = "") {
  const detail = error instanceof ApiError ? error.detail : String(error);
  const code = error instanceof ApiError && error.status ? ` (HTTP ${error.status})` : "";
  return showMessage(`${what} failed${code}: ${detail}${hint ? `. ${hint}` : ""}`);
}

// -- DOM --------------------------------------------------------------------------------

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

// -- forms ------------------------------------------------------------------------------

/** A typed value as the API should judge it: a number when it reads as one, else the
 * text itself (so the API's own message explains what is wrong), or undefined if empty. */
export function numberOrText(text) {
  const trimmed = text.trim();
  if (trimmed === "") return undefined;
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
  const leftover = [];
  let placed = 0;
  for (const part of invalid ? detail.split("; ") : [detail]) {
    const colon = part.indexOf(":");
    const name = colon < 0 ? "" : part.slice(0, colon).trim().split(".").pop();
    const input = name && form.querySelector(`[name="${CSS.escape(name)}"]`);
    const span = input && document.getElementById(`${input.id}-err`);
    if (invalid && span) {
      input.setAttribute("aria-invalid", "true");
      span.textContent = part.slice(colon + 1).trim();
      placed += 1;
    } else {
      leftover.push(part);
    }
  }
  if (leftover.length && general) general.textContent = leftover.join("; ");
  if (!placed) failed(what, error);
}
