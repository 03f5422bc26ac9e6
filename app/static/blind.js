// The blind-test panel: create a session, present its trials, record the subject's
// answers, and at the end show the success rates (Table III) and the confusion matrix.
// The true worlds come from the API only once its reveal policy allows.
// Several rigs may share one database: the list holds every rig's sessions, and another
// rig's is shown read-only (tagged with its rig, none of its controls live), never driven.

import {
  api, clearFormErrors, el, failed, fmt, numberOrText, renderHeatMap, setHidden, setText, showFormErrors, showMessage,
} from "/lib.js";
import { wireReports } from "/reports.js";
import { gate } from "/state.js";

const $ = (id) => document.getElementById(id);
const FINISHED = new Set(["complete", "aborted"]);
const ACTIVE = new Set(["running", "awaiting_guess"]);
const SESSION_POLL_MS = 1000;
const SEED_LOCKED = "tick “Reproducible” to choose the seed (the server draws it otherwise)";

export class BlindPanel {
  constructor(panels) {
    this.panels = panels;
    this.session = null;
    this.timer = null;
    this.busy = false;
    this.asked = 0;
    this.resultsFor = null;
    this.correcting = null; // the trial whose answer the next choice corrects
    this.rigId = null; // this console's rig (GET /api/health): only its sessions are driven
    this.trialsShown = null; // the trial table's words as last drawn
    this.past = []; // the blind sessions last listed (GET /api/blind-sessions)
    panels.onSubjects((subjects) => {
      this.fillSubjects(subjects);
      this.drawPast();
    });
    panels.onWorlds((envs) => this.fillWorlds(envs));
    $("blind-form").addEventListener("submit", (event) => this.create(event));
    // The seed is the caller's only in a reproducible session; otherwise the server draws it.
    $("b-reproducible").addEventListener("change", (event) => {
      gate($("b-seed"), event.target.checked ? null : SEED_LOCKED);
      if (!event.target.checked) $("b-seed").value = "";
    });
    $("blind-next").addEventListener("click", () => this.next());
    $("blind-abort").addEventListener("click", () => this.abort());
    $("results-scope").addEventListener("change", () => this.loadResults());
    $("b-past").addEventListener("change", (event) => event.target.value && this.open(Number(event.target.value)));
    $("blind-correct").addEventListener("click", () => this.startCorrection());
    // Keys 1-8 answer (in the order of the buttons) while the blind tab is open and no
    // field has the focus; Escape stays the e-stop.
    document.addEventListener("keydown", (event) => this.key(event));
    wireReports({
      sessionId: () => (this.session && FINISHED.has(this.session.status) ? this.session.id : null),
      subjectId: () => this.session?.subject_id ?? null,
    });
  }

  key(event) {
    if ($("panel-blind").hidden || !this.session || event.ctrlKey || event.metaKey || event.altKey) return;
    if (event.target.closest?.("input, select, textarea")) return;
    const i = Number(event.key) - 1;
    if (!Number.isInteger(i) || i < 0 || i >= this.session.worlds.length) return;
    const button = $("guess-buttons").children[i];
    if (!button || button.disabled || $("guess-set").disabled) return;
    event.preventDefault();
    button.click();
  }

  /** Open the session that owns the rig (after a reload, say), else the newest open one
   * of this rig (another rig's open session is never picked: it is that rig's to run). */
  async load(session) {
    const sessions = await this.loadPast();
    const owner = session.blind?.session_id;
    const open = sessions.find((s) => !FINISHED.has(s.status) && this.readOnly(s) === null);
    const id = owner ?? open?.id;
    if (id !== undefined) await this.open(id);
  }

  /** Called after every status poll: the countdown comes from the session view. A panel
   * out of sight is not drawn; its tab's opening draws it (shown). */
  update(app) {
    if (app.health?.rig_id) this.rigId = app.health.rig_id;
    this.status = app.session;
    this.state = app.state;
    if (this.session && !$("panel-blind").hidden) this.render();
  }

  /** Its tab is opened: drawn as it was, then as the session is now. */
  shown() {
    if (!this.session) return;
    this.render();
    if (this.timer !== null) this.refresh();
  }

  fillSubjects(subjects) {
    const select = $("b-subject");
    const chosen = select.value;
    const options = subjects.map((s) => el("option", { value: s.id }, `${s.code} (${fmt(s.body_mass_kg, 1)} kg, ${fmt(s.height_m, 2)} m)`));
    select.replaceChildren(...(options.length ? options : [el("option", { value: "" }, "add a subject first")]));
    if (chosen && subjects.some((s) => String(s.id) === chosen)) select.value = chosen;
  }

  /** The worlds a new session may offer: every preset and custom world, the presets
   * ticked at first; what the operator ticked stays through a reload of the list. */
  fillWorlds(envs) {
    const box = $("b-worlds");
    const ticked = new Set([...box.querySelectorAll("input:checked")].map((input) => input.value));
    const first = box.children.length === 0;
    const items = envs.map((env) => el("label", { class: "check" },
      el("input", { type: "checkbox", value: env.slug, checked: first ? env.preset : ticked.has(env.slug) }),
      ` ${env.name}`));
    box.replaceChildren(...items);
  }

  /** Null if this console may change session `s`, else why not: it runs on another rig. */
  readOnly(s) {
    if (this.rigId === null) return "this console's rig is not known yet (the server has not said)";
    if (s.rig_id !== this.rigId) {
      return `session #${s.id} runs on rig ${s.rig_id}; only that rig's console can change it (this is rig ${this.rigId})`;
    }
    return null;
  }

  async loadPast() {
    let sessions = [];
    try {
      // Every rig's sessions (newest first); the rig's id tells this console's own apart.
      const [listed, health] = await Promise.all([
        api("GET", "/api/blind-sessions"),
        this.rigId === null ? api("GET", "/api/health") : null,
      ]);
      sessions = listed;
      if (health) this.rigId = health.rig_id;
    } catch (error) {
      failed("Loading the blind sessions", error);
      return sessions;
    }
    this.past = sessions;
    this.drawPast();
    return sessions;
  }

  /** The list of past sessions, each named by its subject's code: drawn again when the
   * subjects arrive, which may be after the sessions did. */
  drawPast() {
    const sessions = this.past;
    const code = (id) => this.panels.subjects.find((s) => s.id === id)?.code ?? `subject ${id}`;
    const label = (s) => `#${s.id} · ${code(s.subject_id)} · ${s.status} · ${new Date(s.created_at).toLocaleString()}`;
    const own = sessions.filter((s) => this.readOnly(s) === null).map((s) => el("option", { value: s.id }, label(s)));
    const others = sessions.filter((s) => this.readOnly(s) !== null).map((s) =>
      el("option", { value: s.id, "data-rig": s.rig_id }, `${label(s)} · on ${s.rig_id} (read-only)`));
    // With no other rig's session the list is as it always was; else grouped by rig.
    const options = others.length === 0 ? own : [
      own.length ? el("optgroup", { label: `This rig (${this.rigId ?? "not known yet"})` }, own) : null,
      el("optgroup", { label: "Other rigs (read-only here)" }, others),
    ].filter(Boolean);
    $("b-past").replaceChildren(el("option", { value: "" }, sessions.length ? "choose…" : "none yet"), ...options);
  }

  async create(event) {
    event.preventDefault();
    const form = event.currentTarget;
    clearFormErrors(form);
    const reproducible = form.elements.reproducible.checked;
    const body = {
      reveal: form.elements.reveal.value,
      reproducible,
      operator_blind: form.elements.operator_blind.checked,
      environments: [...$("b-worlds").querySelectorAll("input:checked")].map((input) => input.value),
    };
    for (const name of ["subject_id", "repeats", "trial_duration_s", "min_exposure_s"]) {
      const value = numberOrText(form.elements[name].value);
      if (value !== undefined) body[name] = value;
    }
    // As text: a seed may have up to 39 digits, beyond what a JavaScript number holds.
    const seed = form.elements.seed.value.trim();
    if (reproducible && seed) body.seed = seed;
    try {
      const session = await api("POST", "/api/blind-sessions", body);
      showMessage(`Blind session #${session.id} created: ${session.trials.length} trials.`, "info");
      await this.loadPast();
      this.show(session);
    } catch (error) {
      showFormErrors(form, error, "Creating the blind session");
    }
  }

  async open(id) {
    try {
      this.show(await api("GET", `/api/blind-sessions/${id}`));
    } catch (error) {
      failed(`Opening blind session #${id}`, error);
    }
  }

  show(session) {
    this.session = session;
    this.resultsFor = null;
    this.correcting = null; // a correction begun belongs to the session shown before
    $("blind-last").textContent = "";
    // While a session runs, its controls come first and the new-session form folds away
    // (not for another rig's: this console has no controls for it).
    $("blind-new").open = FINISHED.has(session.status) || this.readOnly(session) !== null;
    clearInterval(this.timer);
    this.timer = FINISHED.has(session.status) ? null : setInterval(() => this.refresh(), SESSION_POLL_MS);
    this.renderGuessButtons();
    this.render();
  }

  /** Back in view: the session as it is now (its timer skipped it while hidden). */
  resume() {
    if (this.timer !== null) this.refresh();
  }

  async refresh() {
    // A tab out of view, or this panel out of sight, asks nothing; resume() and shown()
    // catch up when it is back.
    if (!this.session || document.hidden || $("panel-blind").hidden) return;
    // Requests overlap (the timer's and the one after an action); only the answer to
    // the latest may be shown, or an older one would undo what an action just did.
    const ask = ++this.asked;
    try {
      const session = await api("GET", `/api/blind-sessions/${this.session.id}`);
      if (ask === this.asked && this.session && session.id === this.session.id) {
        this.session = session;
        if (FINISHED.has(session.status)) {
          clearInterval(this.timer);
          this.timer = null;
        }
        this.render();
      }
    } catch (error) {
      failed("Reading the blind session", error);
    }
  }

  active() {
    return this.session.trials.find((t) => ACTIVE.has(t.status)) ?? null;
  }

  render() {
    const s = this.session;
    const total = s.trials.length;
    const answered = s.trials.filter((t) => t.status === "guessed").length;
    const interrupted = s.trials.filter((t) => t.status === "interrupted").length;
    const pending = s.trials.find((t) => t.status === "pending");
    const active = this.active();
    const subject = this.panels.subjects.find((x) => x.id === s.subject_id)?.code ?? `subject ${s.subject_id}`;
    // Another rig's session: shown as the API gives it, and nothing here can change it.
    const elsewhere = this.readOnly(s);
    const foreign = elsewhere !== null && this.rigId !== null;
    setHidden($("blind-session"), false);
    $("blind-session").classList.toggle("read-only", elsewhere !== null);
    const title = `Session #${s.id} · ${subject} · ${s.status}${s.operator_blind ? " · operator blind" : ""}` +
      (s.reproducible ? " · reproducible, not blind" : "");
    const tag = foreign ? `on ${s.rig_id}|Read-only here: ${elsewhere}` : "";
    if ($("blind-title").dataset.shown !== `${title}|${tag}`) { // rebuilt only when it changes
      $("blind-title").replaceChildren(title,
        foreign ? el("span", { class: "rig-tag", id: "blind-rig-tag", title: `Read-only here: ${elsewhere}` }, `on ${s.rig_id}`) : null);
      $("blind-title").dataset.shown = `${title}|${tag}`;
    }
    if ($("blind-progress").max !== total) $("blind-progress").max = total;
    if ($("blind-progress").value !== answered + interrupted) $("blind-progress").value = answered + interrupted;
    setText($("blind-progress-text"), `${answered} of ${total} answered${interrupted ? `, ${interrupted} interrupted` : ""}`);
    setText($("blind-state"), this.describe(s, active, pending));
    const finished = FINISHED.has(s.status);
    const why = this.state?.why ?? {};
    const owns = this.status?.blind?.session_id === s.id || !this.status?.blind;
    gate($("blind-next"), elsewhere ?? (this.busy ? "the last request is still under way"
      : active !== null ? `trial ${active.n + 1} is still on`
      : !pending ? "no trials are left"
      : !owns ? `session #${this.status.blind.session_id} owns the rig`
      : why.next ?? null));
    setText($("blind-next"), pending ? `Run trial ${pending.n + 1} of ${total}` : "No trials left");
    // Another rig's session has no controls here (and each stays disabled, saying why).
    for (const id of ["blind-actions", "guess-set", "blind-abort"]) setHidden($(id), finished || elsewhere !== null);
    gate($("blind-abort"), elsewhere);
    const answerWhy = elsewhere ?? (this.correcting !== null ? null
      : this.busy ? "the last request is still under way"
      : active === null ? "no trial is waiting for an answer"
      : why.answer ?? null);
    if ($("guess-set").disabled !== (answerWhy !== null)) $("guess-set").disabled = answerWhy !== null;
    for (const button of $("guess-buttons").children) gate(button, answerWhy);
    setText($("guess-lock"), answerWhy && active ? `Answers are locked: ${answerWhy}.` : "");
    setText($("guess-legend"), this.correcting !== null
      ? `Correcting trial ${this.correcting + 1}'s answer: which world did the subject mean? (keys 1–${s.worlds.length})`
      : `The subject's answer: which world did they feel? (keys 1–${s.worlds.length})`);
    const correctable = this.correctable(s);
    setHidden($("blind-correct"), correctable === null || this.correcting !== null);
    if (correctable !== null) setText($("blind-correct"), `Correct trial ${correctable.n + 1}'s answer (${this.panels.worldName(correctable.guess)})`);
    this.renderTrials(s);
    setHidden($("blind-results"), !finished);
    if (finished && this.resultsFor !== s.id) {
      this.resultsFor = s.id;
      $("blind-new").open = true;
      this.loadResults().then(() => $("blind-results").scrollIntoView({ block: "nearest" }));
    }
  }

  describe(s, active, pending) {
    if (s.status === "complete") return "Session complete: every trial has its answer.";
    if (s.status === "aborted") return "Session aborted.";
    if (this.readOnly(s) !== null) {
      // Only what the API gives: this rig's countdown and state say nothing of that rig.
      const where = s.rig_id;
      const now = active?.status === "running" ? `Trial ${active.n + 1} is on at rig ${where}: the world is hidden.`
        : active ? `Trial ${active.n + 1}: presentation over; rig ${where}'s console takes the answer.`
        : pending ? `Trial ${pending.n + 1} waits for rig ${where}'s console.`
        : "";
      return `${now} Shown read-only: only rig ${where}'s console runs its trials, takes its answers or aborts it.`.trim();
    }
    const state = this.state;
    if (active?.status === "running") {
      const blind = this.status?.blind;
      const left = blind && blind.session_id === s.id ? blind.trial_ends_in_s : null;
      const time = left ? ` ${Math.ceil(left)} s left.` : "";
      const unlock = blind?.answers_unlock_in_s;
      const answers = unlock > 0 ? ` Answers unlock in ${Math.ceil(unlock)} s.` : " The subject may answer now.";
      return `Trial ${active.n + 1} is on: the world is hidden.${time}${answers}`;
    }
    if (active) return `Trial ${active.n + 1}: presentation over. Enter the subject's answer.`;
    const last = [...s.trials].filter((t) => t.started_at).sort((a, b) => a.started_at.localeCompare(b.started_at)).pop();
    const lost = last?.status === "interrupted"
      ? `Trial ${last.n + 1} was interrupted (${(last.exposure_s ?? 0).toFixed(1)} s presented): not scored, its world comes again later. `
      : "";
    if (pending && state && state.why.next) return `${lost}Trial ${pending.n + 1} waits: ${state.why.next}.`;
    if (pending) return `${lost}Ready for trial ${pending.n + 1}.`;
    return "";
  }

  /** The latest answer, if the server would take its one correction now. */
  correctable(s) {
    if (FINISHED.has(s.status) || s.reveal !== "at_end" || this.active() || this.readOnly(s) !== null) return null;
    const started = s.trials.filter((t) => t.started_at).sort((a, b) => a.started_at.localeCompare(b.started_at));
    const last = started.pop();
    return last && last.status === "guessed" && last.first_guess === null ? last : null;
  }

  startCorrection() {
    const trial = this.correctable(this.session);
    if (!trial) return;
    this.correcting = trial.n;
    this.render();
  }

  renderTrials(s) {
    const name = (slug) => (slug ? this.panels.worldName(slug) : "hidden");
    const cells = s.trials.map((t) => [
      t.status === "interrupted",
      String(t.n + 1),
      t.status.replace("_", " ") + (t.requeued_from !== null ? ` (again for #${t.requeued_from + 1})` : ""),
      t.started_at ? name(t.world) : "–",
      t.exposure_s === null ? "–" : t.exposure_s.toFixed(1),
      t.guess ? (t.first_guess ? `${name(t.guess)} (first: ${name(t.first_guess)})` : name(t.guess)) : "–",
      t.events === null ? (t.status === "pending" ? "" : "hidden") : t.events.length ? t.events.join("; ") : "none",
    ]);
    // Redrawn at every poll: the rows are rebuilt only when a word of them changed.
    const key = JSON.stringify(cells);
    if (key === this.trialsShown) return;
    this.trialsShown = key;
    const rows = cells.map(([muted, n, status, world, exposure, answer, events]) =>
      el("tr", { class: muted ? "muted" : undefined },
        el("td", { class: "num" }, n), el("td", {}, status), el("td", {}, world),
        el("td", { class: "num" }, exposure), el("td", {}, answer), el("td", {}, events)));
    $("blind-trials").tBodies[0].replaceChildren(...rows);
  }

  renderGuessButtons() {
    const buttons = this.session.worlds.map((slug, i) => {
      const button = el("button", { type: "button", class: "btn", "data-slug": slug, "aria-keyshortcuts": String(i + 1) },
        el("kbd", {}, String(i + 1)), ` ${this.panels.worldName(slug)}`);
      button.addEventListener("click", () => this.guess(slug));
      return button;
    });
    $("guess-buttons").replaceChildren(...buttons);
  }

  async next() {
    if (this.readOnly(this.session) !== null) return;
    this.busy = true;
    this.render();
    try {
      await api("POST", `/api/blind-sessions/${this.session.id}/next`);
    } catch (error) {
      failed("Starting the next trial", error);
    }
    this.busy = false;
    await this.refresh();
    $("blind-state").focus(); // the button just pressed is disabled now
  }

  async guess(slug) {
    if (this.readOnly(this.session) !== null) return;
    if (this.correcting !== null) {
      await this.correct(this.correcting, slug);
      return;
    }
    const active = this.active();
    if (!active) return;
    this.busy = true;
    this.render();
    try {
      const trial = await api("POST", `/api/blind-sessions/${this.session.id}/trials/${active.n}/guess`, { environment: slug });
      const answer = this.panels.worldName(slug);
      const verdict = trial.world === null ? "" : ` — ${trial.correct ? "correct" : `it was ${this.panels.worldName(trial.world)}`}`;
      $("blind-last").textContent = `Trial ${trial.n + 1}: the answer "${answer}" is recorded${verdict}.`;
    } catch (error) {
      failed("Recording the answer", error);
    }
    this.busy = false;
    await this.refresh();
    $("blind-state").focus();
  }

  async correct(n, slug) {
    this.correcting = null;
    this.busy = true;
    this.render();
    try {
      const trial = await api("POST", `/api/blind-sessions/${this.session.id}/trials/${n}/correction`, { environment: slug });
      $("blind-last").textContent = `Trial ${trial.n + 1}: the answer is corrected to "${this.panels.worldName(trial.guess)}" (first answer "${this.panels.worldName(trial.first_guess)}" kept).`;
    } catch (error) {
      failed("Correcting the answer", error);
    }
    this.busy = false;
    await this.refresh();
  }

  async abort() {
    if (this.readOnly(this.session) !== null) return;
    // An aborted session cannot be resumed: its pending trials are never presented.
    if (!window.confirm(`Abort session #${this.session.id}? Its remaining trials will not be presented.`)) return;
    try {
      this.show(await api("POST", `/api/blind-sessions/${this.session.id}/abort`));
      showMessage(`Session #${this.session.id} aborted.`, "info");
      await this.loadPast();
    } catch (error) {
      failed("Aborting the session", error);
    }
  }

  // -- results ------------------------------------------------------------------------------

  async loadResults() {
    const s = this.session;
    if (!s) return;
    const scope = $("results-scope").value;
    const path = {
      session: `/api/blind-sessions/${s.id}/results`,
      subject: `/api/blind-results?subject_id=${s.subject_id}`,
      all: "/api/blind-results",
    }[scope];
    try {
      this.renderResults(await api("GET", path));
    } catch (error) {
      failed("Loading the results", error);
    }
  }

  renderResults(r) {
    const name = (slug) => this.panels.worldName(slug);
    const pct = (x, digits = 0) => (x === null ? "–" : `${(100 * x).toFixed(digits)} %`);
    const sessions = r.session_ids.length === 1 ? "1 session" : `${r.session_ids.length} sessions`;
    const correct = r.confusion.matrix.reduce((sum, row, i) => sum + row[i], 0);
    $("results-summary").textContent =
      `${sessions}, ${r.n_trials} answered trials${r.n_unanswered ? ` (${r.n_unanswered} unanswered)` : ""}: ` +
      `accuracy ${pct(r.accuracy)} (${correct} of ${r.n_trials}; chance ${pct(r.chance, 1)}), ` +
      `p = ${r.p_value < 1e-4 ? r.p_value.toExponential(1) : r.p_value.toFixed(4)} (exact test against chance), ` +
      `Cohen's κ = ${r.kappa === null ? "–" : r.kappa.toFixed(2)}.` +
      (r.reproducible_sessions.length
        ? ` Not blind: session${r.reproducible_sessions.length > 1 ? "s" : ""} ` +
          `${r.reproducible_sessions.map((id) => `#${id}`).join(", ")} used a chosen seed.`
        : "");
    const rows = r.labels.map((slug, i) => {
      const n = r.confusion.matrix[i].reduce((a, b) => a + b, 0);
      return el("tr", {}, el("th", { scope: "row" }, name(slug)),
        el("td", { class: "num" }, pct(r.success_rate[slug])),
        el("td", { class: "num" }, n ? `${r.confusion.matrix[i][i]} of ${n}` : "none"));
    });
    $("results-table").tBodies[0].replaceChildren(...rows);
    renderHeatMap($("confusion"), r, name);
  }
}
