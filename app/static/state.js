// One truth for the console's state. Every status word, panel, button and the subject
// display derive what they show from `deriveState(health, session)`, computed once per
// poll, so two parts of the page can never disagree (a "walking" beside a FAULT, a
// "Run trial" live in an e-stop).

const JOINTS = { 1: "hip", 2: "knee" };
const SENSORS = {
  theta: "angle encoder",
  omega: "velocity reading",
  tau_int: "interaction-torque sensor (load cell)",
  tau: "drive command",
};

/** The supervisor's cause in plain words: what happened, on which joint. */
export function plainCause(cause) {
  if (!cause) return "";
  let m = cause.match(/^non-finite (theta|omega|tau_int|tau)([12])/);
  if (m) return `the ${JOINTS[m[2]]} ${SENSORS[m[1]]} gave no valid number`;
  m = cause.match(/^implausible (theta|omega|tau_int|tau)([12]) = (.*)$/);
  if (m) return `the ${JOINTS[m[2]]} ${SENSORS[m[1]]} read an impossible value (${m[3]})`;
  m = cause.match(/^frozen (encoder|loadcell)_seq/);
  if (m) return `the ${m[1] === "encoder" ? "joint encoders" : "load cells"} stopped sending new readings (frozen)`;
  m = cause.match(/^(non-finite|implausible) grf_n(.*)$/);
  if (m) return `the insole's ground-force reading was ${m[1] === "non-finite" ? "not a number" : `impossible${m[2]}`}`;
  m = cause.match(/^tick overrun: (.*)$/);
  if (m) return `the control loop ran late (${m[1]})`;
  m = cause.match(/^(hip|knee) drive does not follow its command/);
  if (m) return `the ${m[1]} drive did not follow its command, so the drives were powered off`;
  m = cause.match(/^injected by the operator: (\w+)/);
  if (m) return `a simulated fault (${m[1].replaceAll("_", " ")}) injected from the console`;
  m = cause.match(/^operator(?:: (.*))?$/);
  if (m) return `the e-stop was pressed${m[1] ? ` (${m[1]})` : ""}`;
  return cause;
}

const STOPPED = {
  fault: "the rig is in a fault",
  estop: "the e-stop is engaged",
  rig_down: "the rig process has stopped",
};
const NEXT_STEP = {
  fault: "Check the subject, clear the cause (the Safety tab has the log), then press Reset.",
  estop: "When the subject is safe, press Reset, then Start walking.",
  rig_down: "Press Reset to start a fresh rig.",
};

/**
 * Degraded loop timing from /api/health's `timing`: a warning, never a stop (the rig
 * keeps running and the state stays what it is). Null while the timing is good.
 * words: the bar's label; figures: the worst stall (ms) and the share of late ticks (%)
 * in the last 10 s; hint: what to do, as the server says it.
 */
export function timingWarning(health) {
  const timing = health?.timing;
  if (!timing?.degraded) return null;
  // Two significant digits or whole units: "11 ms", "4.2 ms"; "0.12 %", "5.3 %", "12 %".
  const short = (x) => (x < 1 ? x.toFixed(2) : x < 10 ? x.toFixed(1) : x.toFixed(0));
  return {
    words: "Timing degraded",
    figures: `worst stall ${short(timing.worst_stall_ms)} ms · ${short(100 * timing.late_share)} % late`,
    hint: timing.hint ?? "",
    sinceS: timing.since_s,
  };
}

/**
 * The console's state from the latest /api/health and /api/session.
 *
 * key: offline | rig_down | estop | fault | stopping | walking | standing | idle
 * trial: null | "presenting" | "awaiting" (a blinded trial's phase)
 * timing: null, or degraded loop timing (timingWarning): beside the state, never in it
 * why: for each action, null when it can act, else the reason it cannot (shown on hover).
 */
export function deriveState(health, session, offline = false) {
  if (offline || !health || !session) {
    const reason = "the server cannot be reached";
    return {
      key: "offline", words: "Offline", tone: "bad", cause: "", next: "",
      trial: null, answersIn: null, timing: null,
      why: { start: reason, stop: reason, reset: reason, next: reason, answer: reason, settings: reason, worlds: reason },
    };
  }
  const safety = health.safety;
  const ramping = Boolean(safety.ramping);
  let key;
  if (!health.rig.alive) key = "rig_down";
  else if (safety.state === "estop") key = "estop";
  else if (safety.state === "fault") key = "fault";
  else if (ramping) key = "stopping";
  else if (safety.state === "active") key = session.walking ? "walking" : "standing";
  else key = "idle";
  const words = {
    rig_down: "Rig stopped", estop: "E-stop", fault: "Fault", stopping: "Stopping",
    walking: "Walking", standing: "Standing (drives on)", idle: "Idle (drives off)",
  }[key];
  const tone = { rig_down: "bad", estop: "bad", fault: "bad", stopping: "warn", walking: "ok", standing: "ok", idle: "idle" }[key];
  // The latest fault, not the first: a new fault after an old overrun names itself.
  const last = safety.last_event;
  const latest = (key === "fault" && last?.kind === "fault" && last.cause) ? last.cause : safety.cause;
  // The first cause is the root of a cascade (a late tick, then a drive cut): both show.
  const root = safety.cause && latest !== safety.cause ? `; it began with: ${plainCause(safety.cause)}` : "";
  const cause = key === "rig_down" ? `the rig process has stopped (${health.rig.exit ?? "unknown"})` : `${plainCause(latest)}${root}`;
  const stopped = ["estop", "fault", "rig_down"].includes(key);

  const blind = session.blind;
  let trial = null;
  let answersIn = null;
  if (blind && blind.trial_n !== null) {
    trial = blind.trial_ends_in_s !== null && blind.trial_ends_in_s > 0 ? "presenting" : "awaiting";
    answersIn = trial === "presenting" ? blind.answers_unlock_in_s : 0;
  }
  const now = words.toLowerCase();
  // A calibration routine owns the robot until it ends (the subject's page follows it).
  const calibrating = session.calibrating
    ? `${session.subject_on_rig?.code ?? "a subject"} is being calibrated; wait for it or abort it on the subject's page`
    : null;
  const why = {
    start: stopped ? `${STOPPED[key]}: ${NEXT_STEP[key][0].toLowerCase()}${NEXT_STEP[key].slice(1)}`
      : calibrating ? calibrating
      : key === "walking" ? "the subject is already walking"
      : key === "stopping" ? "the stop is still under way: the torque ramps to zero"
      : null,
    // Stop also ends a calibration (nothing is stored).
    stop: key === "walking" || calibrating ? null : "the subject is not walking",
    reset: !stopped ? "nothing to reset: there is no fault or e-stop"
      : ramping ? "the torque is still ramping to zero; reset once it is done"
      : null,
    next: trial !== null ? `trial ${blind.trial_n + 1} is still on`
      : key !== "walking" ? `the subject must be walking to feel a trial (now: ${now})`
      : blind?.blending_out_s ? "the interrupted trial's world is still blending out (a second or two)"
      : null,
    answer: trial === null ? "no trial is waiting for an answer"
      : answersIn > 0 ? `answers unlock in ${Math.ceil(answersIn)} s, ${blind.answers_unlock_in_s < blind.trial_ends_in_s - 0.1 ? "after the minimum exposure" : "when the presentation ends"}`
      : null,
    settings: session.blind ? "a blind session fixed the speed and the support until it ends" : calibrating,
    worlds: session.blinded ? "a blind session hides the world until it ends" : calibrating,
  };
  // Degraded timing with the rig stopped says nothing the stop does not say louder.
  const timing = key === "rig_down" ? null : timingWarning(health);
  return { key, words, tone, cause, next: NEXT_STEP[key] ?? "", trial, answersIn, timing, why };
}

/** Enable `button` if `reason` is null; else disable it and say why on hover. */
export function gate(button, reason) {
  const disabled = reason !== null;
  // Only a change is written: gates are set again at every poll.
  if (button.disabled !== disabled) button.disabled = disabled;
  if (reason === null) {
    if (button.hasAttribute("title")) button.removeAttribute("title");
  } else if (button.title !== `Not now: ${reason}`) {
    button.title = `Not now: ${reason}`;
  }
}
