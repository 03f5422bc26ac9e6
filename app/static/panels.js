// The console's panels for worlds, subjects, recordings and safety. Each renders from
// the API's answers; none keeps state the server does not have.

import { gate, plainCause } from "/state.js";
import {
  api, clearFormErrors, clock, currentToken, el, failed, fmt, numberOrText, setClass, setHidden, setText, setTitle, showFormErrors,
  showMessage, sig,
} from "/lib.js";

const BLINDED = "a blind session hides the world until it ends";
const $ = (id) => document.getElementById(id);

// The swatch on top of each card: the same colour family the 3D viewer uses.
const SWATCH = {
  water: "#3c8ce6", olive_oil: "#b4a81e", honey: "#eb960f", peanut_butter: "#965f32",
  earth: "#6eaaeb", moon: "#8c8c94", mars: "#b05630", jupiter: "#c4925f",
};

/** An intensity as a percentage: "11 %", "8.4 %" (never "100 %" short of all of it). */
export function percent(x) {
  const p = 100 * x;
  return `${p < 10 ? p.toFixed(1) : p >= 99.5 && p < 100 ? "99" : p.toFixed(0)}\u00a0%`;
}

/** A maximum as a percentage, rounded down, so that every value shown is accepted. */
export function percentDown(x) {
  const p = 100 * x;
  return `${p < 10 ? (Math.floor(p * 10) / 10).toFixed(1) : Math.floor(p)}\u00a0%`;
}

/** A maximum intensity to three decimals, rounded down (the server's "use at most"). */
function fractionDown(x) {
  return String(Math.floor(x * 1000 + 1e-9) / 1000);
}

export class Panels {
  constructor() {
    this.envs = [];
    this.feasibility = {}; // slug -> the world's a_max at the settings in settingsKey
    this.settingsKey = null;
    this.session = null;
    this.subjects = [];
    this.blinded = null;
    this.lastEvent = undefined;
    this.subjectListeners = [];
    this.worldListeners = [];
    $("world-form").addEventListener("submit", (event) => this.addWorld(event));
    $("intensity-form").addEventListener("submit", (event) => this.setIntensity(event));
    $("intensity").addEventListener("input", () => {
      this.intensityTyped = this.session?.environment?.slug ?? null;
    });
    this.intensityTyped = null; // the world's slug while the field holds unapplied text
    $("subject-form").addEventListener("submit", (event) => this.addSubject(event));
    $("rec-form").addEventListener("submit", (event) => this.startRecording(event));
    $("rec-stop").addEventListener("click", () => this.stopRecording());
    $("fault-form").addEventListener("submit", (event) => this.injectFault(event));
    $("fault-clear").addEventListener("click", () => this.clearFaults());
  }

  async load() {
    await Promise.all([this.loadWorlds(), this.loadSubjects(), this.loadRecordings(), this.loadEvents()]);
  }

  /** Called when a tab is opened: its lists are fetched afresh. */
  shown(tabId) {
    if (tabId === "tab-subjects") this.loadSubjects();
    if (tabId === "tab-recordings") this.loadRecordings();
    if (tabId === "tab-safety") this.loadEvents();
  }

  /** Called after every status poll. */
  update(app) {
    const { session, health } = app;
    this.session = session;
    // The subject on the rig and its estimate move every world's a_max as the settings do.
    const rig = session.subject_on_rig;
    const settingsKey = `${session.settings.walking_speed_m_s}|${session.settings.body_weight_support}|${rig.subject_id}|${rig.calibration_id}`;
    if (session.blinded !== this.blinded) {
      // Entering or leaving a blinded trial hides or restores the worlds' parameters.
      this.blinded = session.blinded;
      this.loadWorlds();
    } else if (settingsKey !== this.settingsKey && !this.blinded) {
      this.loadFeasibility(); // a new speed, support or leg moves every world's a_max
      if (this.settingsKey !== null) clearFormErrors($("intensity-form")); // about the old a_max
    }
    this.settingsKey = settingsKey;
    this.markCurrentWorld(session, app.state?.why.worlds ?? (session.blinded ? BLINDED : null));
    this.showIntensity(session);
    const rec = session.recording_id;
    setText($("rec-state"), rec === null ? "Not recording." : `Recording #${rec} is running.`);
    gate($("rec-start"), rec !== null ? `recording #${rec} is running; stop it first` : null);
    gate($("rec-stop"), rec === null ? "no recording is running" : null);
    const { state, cause, last_event: last } = health.safety;
    const chip = $("safety-state");
    setText(chip, state);
    setClass(chip, `chip state-${state}`);
    setText($("safety-cause"), plainCause(cause));
    setTitle($("safety-cause"), cause || "");
    const badge = $("safety-badge");
    setHidden(badge, state !== "fault" && state !== "estop");
    setText(badge, "!");
    if (badge.getAttribute("aria-label") !== state) badge.setAttribute("aria-label", state);
    const key = last ? `${last.t_s}|${last.cause}` : null;
    if (key !== this.lastEvent) {
      this.lastEvent = key;
      this.loadEvents();
    }
  }

  worldName(slug) {
    return this.envs.find((env) => env.slug === slug)?.name ?? slug;
  }

  onSubjects(listener) {
    this.subjectListeners.push(listener);
  }

  onWorlds(listener) {
    this.worldListeners.push(listener);
  }

  // -- worlds ---------------------------------------------------------------------------

  async loadWorlds() {
    try {
      this.envs = await api("GET", "/api/environments");
    } catch (error) {
      failed("Loading the worlds", error);
      return;
    }
    this.renderWorlds();
    this.loadFeasibility();
  }

  /** Each world's a_max at the current settings, on its card ("max 11 % at 0.56 m/s"). */
  async loadFeasibility() {
    if (this.blinded) return;
    const answers = await Promise.allSettled(
      this.envs.map((env) => api("GET", `/api/environments/${encodeURIComponent(env.slug)}/feasibility`)),
    );
    this.feasibility = {};
    answers.forEach((answer, i) => {
      if (answer.status === "fulfilled") this.feasibility[this.envs[i].slug] = answer.value;
    });
    for (const card of document.querySelectorAll(".world-card")) {
      const f = this.feasibility[card.dataset.slug];
      const line = card.querySelector(".a-max");
      // No-break spaces keep a number with its unit when the card wraps the line.
      line.textContent = f ? `max ${percentDown(f.a_max)} at ${f.walking_speed_m_s.toFixed(2)}\u00a0m/s` : "";
      line.title = f
        ? f.a_max >= 1
          ? "the whole world fits the actuators at this speed and support"
          : f.binding === "lift"
            ? `beyond ${percentDown(f.a_max)} the leg would float so strongly that the knee is pushed into hyperextension`
            : `beyond ${percentDown(f.a_max)} the ${f.binding === "motor" ? "motor torque" : "rendered torque"} would come within ${Math.round(100 * f.margin)} % of its limit`
        : "";
    }
  }

  showIntensity(session) {
    const input = $("intensity");
    const form = $("intensity-form");
    const off = session.blinded || !session.environment;
    for (const control of form.elements) gate(control, off ? BLINDED : null);
    if (off) {
      if (input.value !== "") input.value = "";
      setText($("intensity-hint"), session.blinded ? "hidden during the blind session" : "");
      return;
    }
    const { value, requested, a_max: aMax } = session.intensity;
    // What the therapist typed stays until it is applied or the world changes, so a
    // refused value can be read beside its error.
    const slug = session.environment.slug;
    if (this.intensityTyped && this.intensityTyped !== slug) this.intensityTyped = null;
    const shown = requested === "auto" ? "auto" : String(Number(requested.toFixed(3)));
    if (document.activeElement !== input && !this.intensityTyped && input.value !== shown) input.value = shown;
    const speed = session.settings.walking_speed_m_s.toFixed(2);
    setText($("intensity-hint"), `${session.environment.name} at ${percent(value)}${requested === "auto" ? " (auto)" : ""} · at most ${fractionDown(aMax)} (${percentDown(aMax)}) at ${speed} m/s · or auto (also when empty)`);
  }

  async setIntensity(event) {
    event.preventDefault();
    const form = event.currentTarget;
    clearFormErrors(form);
    const slug = this.session?.environment?.slug;
    if (!slug) return;
    const text = form.elements.intensity.value.trim();
    const intensity = text.toLowerCase() === "auto" || text === "" ? "auto" : numberOrText(text);
    try {
      const session = await api("PUT", "/api/session/environment", { environment: slug, intensity });
      this.intensityTyped = null;
      form.elements.intensity.blur();
      this.showIntensity(session);
      showMessage(`${session.environment.name} at ${percent(session.intensity.value)}: the torque blends over.`, "info");
    } catch (error) {
      showFormErrors(form, error, "Setting the intensity");
    }
  }

  renderWorlds() {
    const cards = $("world-cards");
    cards.replaceChildren(...this.envs.map((env) => this.worldCard(env)));
    $("worlds-locked").hidden = !this.blinded;
    for (const listener of this.worldListeners) listener(this.envs);
  }

  worldCard(env) {
    const hidden = env.parameters_hidden;
    const row = (term, value) => [el("dt", {}, term), el("dd", {}, hidden ? "hidden" : value)];
    const card = el(
      "button",
      {
        type: "button",
        class: "world-card",
        "data-slug": env.slug,
        "aria-pressed": "false",
        disabled: this.blinded,
        style: { "--swatch": SWATCH[env.slug] ?? "#7a8899" },
      },
      el("span", { class: "name" }, env.name),
      el(
        "dl",
        {},
        row("g", `${fmt(env.g)} m/s²`),
        row("ρ", `${fmt(env.rho, 1)} kg/m³`),
        row("μ", `${sig(env.mu)} Pa·s`),
        row("Re", sig(env.re)),
        row("C_D", fmt(env.cd, 2)),
      ),
      el("span", { class: "a-max" }, ""),
      el("span", { class: "on", hidden: true }, "ON"),
    );
    card.setAttribute("aria-label", `${env.name}${hidden ? "" : `: g ${fmt(env.g)}, density ${fmt(env.rho, 1)}, viscosity ${sig(env.mu)}`}`);
    card.addEventListener("click", () => this.chooseWorld(env));
    if (env.preset) return card;
    const wrap = el("div", { class: "custom-card" }, card);
    const remove = el(
      "button",
      { type: "button", class: "btn small del", disabled: this.blinded, title: this.blinded ? `Not now: ${BLINDED}` : undefined },
      `Delete ${env.name}`,
    );
    remove.addEventListener("click", () => this.deleteWorld(env));
    wrap.append(remove);
    return wrap;
  }

  markCurrentWorld(session, why) {
    const current = session.blinded ? null : session.environment?.slug;
    for (const card of document.querySelectorAll(".world-card")) {
      const on = card.dataset.slug === current;
      if (card.getAttribute("aria-pressed") !== String(on)) card.setAttribute("aria-pressed", String(on));
      setHidden(card.querySelector(".on"), !on);
      gate(card, why); // blinded, or a calibration runs
    }
  }

  async chooseWorld(env) {
    const on = this.session?.environment;
    if (on && on.slug === env.slug) {
      // A click on the world already on must not undo the intensity set for it.
      showMessage(`${env.name} is already on, at ${percent(this.session.intensity.value)}; set its intensity in the field above.`, "info");
      return;
    }
    try {
      const session = await api("PUT", "/api/session/environment", { environment: env.slug });
      this.showIntensity(session);
      const at = session.intensity.value < 1 ? ` at ${percent(session.intensity.value)}, as much as the actuators render here` : " at full intensity";
      showMessage(`Rendering ${env.name}${at}: the torque blends over from the previous world.`, "info");
    } catch (error) {
      failed(`Switching to ${env.name}`, error);
    }
  }

  async addWorld(event) {
    event.preventDefault();
    const form = event.currentTarget;
    clearFormErrors(form);
    const body = { name: form.elements.name.value.trim() };
    for (const name of ["g", "rho", "mu"]) {
      const value = numberOrText(form.elements[name].value);
      if (value !== undefined) body[name] = value;
    }
    try {
      const env = await api("POST", "/api/environments", body);
      form.reset();
      showMessage(`Added the world ${env.name} (Re ${sig(env.re)}, C_D ${fmt(env.cd, 2)}).`, "info");
      await this.loadWorlds();
    } catch (error) {
      showFormErrors(form, error, "Adding the world");
    }
  }

  async deleteWorld(env) {
    try {
      await api("DELETE", `/api/environments/${encodeURIComponent(env.slug)}`);
      showMessage(`Deleted the world ${env.name}.`, "info");
      await this.loadWorlds();
    } catch (error) {
      failed(`Deleting ${env.name}`, error);
    }
  }

  // -- subjects ---------------------------------------------------------------------------

  async loadSubjects() {
    try {
      this.subjects = await api("GET", "/api/subjects");
    } catch (error) {
      failed("Loading the subjects", error);
      return;
    }
    // The subject's page (edit, history, reports) opens in its own tab; the token travels
    // in the fragment, which no server sees.
    const page = (s) => `/subjects/${s.id}#token=${encodeURIComponent(currentToken())}`;
    const rows = this.subjects.map((s) =>
      el("tr", {}, el("td", {}, el("a", { href: page(s), target: "_blank", rel: "noopener", title: `${s.code}'s page: edit, sessions, reports` }, s.code)),
        el("td", { class: "num" }, fmt(s.body_mass_kg, 1)),
        el("td", { class: "num" }, fmt(s.height_m, 2)), el("td", {}, s.notes), el("td", {}, clock(s.created_at))));
    $("subjects-table").tBodies[0].replaceChildren(...(rows.length ? rows : [emptyRow(5, "No subjects yet.")]));
    const chosen = $("r-subject").value;
    $("r-subject").replaceChildren(el("option", { value: "" }, "none"),
      ...this.subjects.map((s) => el("option", { value: s.id }, s.code)));
    $("r-subject").value = this.subjects.some((s) => String(s.id) === chosen) ? chosen : "";
    for (const listener of this.subjectListeners) listener(this.subjects);
  }

  async addSubject(event) {
    event.preventDefault();
    const form = event.currentTarget;
    clearFormErrors(form);
    const body = { code: form.elements.code.value.trim(), notes: form.elements.notes.value };
    for (const name of ["body_mass_kg", "height_m"]) {
      const value = numberOrText(form.elements[name].value);
      if (value !== undefined) body[name] = value;
    }
    try {
      const subject = await api("POST", "/api/subjects", body);
      form.reset();
      showMessage(`Added subject ${subject.code}.`, "info");
      await this.loadSubjects();
    } catch (error) {
      showFormErrors(form, error, "Adding the subject");
    }
  }

  // -- recordings ---------------------------------------------------------------------------

  async loadRecordings() {
    let recordings;
    try {
      recordings = await api("GET", "/api/recordings");
    } catch (error) {
      failed("Loading the recordings", error);
      return;
    }
    const rows = recordings.map((r) => {
      const running = r.n_samples === null;
      const download = el(
        "button",
        { type: "button", class: "btn small", disabled: running, title: running ? "stop the recording first" : "" },
        `Download #${r.id}`,
      );
      download.addEventListener("click", () => this.download(r.csv_url, `recording-${r.id}.csv`, r.id));
      // The same samples for OpenSim, once stopped: links fetched with the token as the CSV is.
      const opensim = running ? [] : [
        " ", this.fileLink(r.mot_url, `recording-${r.id}.mot`, r.id, ".mot", "the joint angles (degrees) as an OpenSim motion file"),
        " ", this.fileLink(r.sto_url, `recording-${r.id}.sto`, r.id, ".sto", "the joint torques (N m) as an OpenSim storage file"),
      ];
      const samples = running ? "running" : String(r.n_samples);
      // A recording made in a stop holds no walk: it says so, not only its numbers.
      const stopped = r.all_stopped
        ? el("span", { class: "chip state-fault", title: "every sample was taken in a fault or an e-stop: nothing was rendered" }, "all in a stop")
        : r.stopped_samples ? el("span", { class: "hint", title: "samples taken in a fault or an e-stop" }, ` (${r.stopped_samples} in a stop)`) : null;
      const world = r.world_hidden ? "hidden" : (r.world ? `${this.worldName(r.world)} · ${r.intensity === null ? "–" : `${Math.round(100 * r.intensity)} %`}` : "–");
      return el("tr", {}, el("td", {}, String(r.id)), el("td", {}, r.label), el("td", {}, r.subject_code ?? "–"),
        el("td", {}, world),
        el("td", { class: "num" }, `${fmt(r.sample_rate_hz, 0)} Hz`), el("td", {}, clock(r.started_at)),
        el("td", { class: "num" }, samples, stopped), el("td", {}, download, opensim));
    });
    $("rec-table").tBodies[0].replaceChildren(...(rows.length ? rows : [emptyRow(8, "No recordings yet.")]));
  }

  async startRecording(event) {
    event.preventDefault();
    const form = event.currentTarget;
    clearFormErrors(form);
    const body = { label: form.elements.label.value.trim() };
    const rate = numberOrText(form.elements.sample_rate_hz.value);
    if (rate !== undefined) body.sample_rate_hz = rate;
    if (form.elements.subject_id.value) body.subject_id = Number(form.elements.subject_id.value);
    try {
      const rec = await api("POST", "/api/recordings/start", body);
      showMessage(`Recording #${rec.id} started at ${fmt(rec.sample_rate_hz, 0)} Hz.`, "info");
      await this.loadRecordings();
    } catch (error) {
      showFormErrors(form, error, "Starting the recording");
    }
  }

  async stopRecording() {
    try {
      const rec = await api("POST", "/api/recordings/stop");
      showMessage(`Recording #${rec.id} stopped: ${rec.n_samples} samples.`, "info");
      await this.loadRecordings();
    } catch (error) {
      failed("Stopping the recording", error);
    }
  }

  fileLink(path, filename, id, text, title) {
    const link = el("a", { href: path, title }, text);
    link.addEventListener("click", (event) => {
      event.preventDefault();
      this.download(path, filename, id);
    });
    return link;
  }

  async download(path, filename, id) {
    // A plain link could not send the token header, so the file is fetched and handed
    // to the browser as a blob.
    try {
      const response = await api("GET", path);
      const url = URL.createObjectURL(await response.blob());
      const link = el("a", { href: url, download: filename });
      document.body.append(link);
      link.click();
      link.remove();
      setTimeout(() => URL.revokeObjectURL(url), 10000);
    } catch (error) {
      failed(`Downloading recording #${id}`, error);
    }
  }

  // -- safety -------------------------------------------------------------------------------

  async loadEvents() {
    let events;
    try {
      events = await api("GET", "/api/safety-events?limit=100");
    } catch (error) {
      failed("Loading the safety log", error);
      return;
    }
    // A fault that repeats (newest first) is one row with a count and its time span.
    const runs = [];
    for (const e of events) {
      const last = runs.at(-1);
      const same = last && last.e.kind === e.kind && last.e.cause === e.cause && last.e.joint === e.joint
        && last.e.from_state === e.from_state && last.e.to_state === e.to_state;
      if (same) {
        last.count += 1;
        last.first = e;
      } else {
        runs.push({ e, first: e, count: 1 });
      }
    }
    const rows = runs.map(({ e, first, count }) =>
      el("tr", { class: `ev-${e.kind}` },
        el("td", {}, count > 1 ? `${clock(first.wall_time)}–${clock(e.wall_time)}` : clock(e.wall_time)),
        el("td", { class: "num" }, fmt(e.t_s, 3)),
        el("td", {}, e.joint ?? "–"), el("td", {}, e.from_state === e.to_state ? e.kind : `${e.from_state} → ${e.to_state}`),
        el("td", {}, e.cause, count > 1 ? el("strong", { class: "repeat" }, ` ×${count}`) : null)));
    $("events-table").tBodies[0].replaceChildren(...(rows.length ? rows : [emptyRow(5, "No safety events.")]));
  }

  async injectFault(event) {
    event.preventDefault();
    const form = event.currentTarget;
    clearFormErrors(form);
    const body = { type: form.elements.type.value, joint: form.elements.joint.value };
    const value = numberOrText(form.elements.value.value);
    if (value !== undefined) body.value = value;
    try {
      const result = await api("POST", "/api/sim/faults", body);
      showMessage(`Injected ${result.type} on the ${result.joint} at t = ${fmt(result.injected_at_t_s, 3)} s.`, "info");
      await this.loadEvents();
    } catch (error) {
      showFormErrors(form, error, "Injecting the fault");
    }
  }

  async clearFaults() {
    try {
      await api("DELETE", "/api/sim/faults");
      showMessage("Simulated faults repaired; reset the safety state to continue.", "info");
    } catch (error) {
      failed("Repairing the simulated faults", error);
    }
  }
}

function emptyRow(span, text) {
  return el("tr", { class: "empty" }, el("td", { colspan: span }, text));
}

