// The subject's display: where the ankle should be (green) and where it is (red), from
// the telemetry WebSocket, as in the paper's visual feedback. It shows nothing about
// the world: frames may carry its name outside blinded trials, and it is never read.
// When the walk stops (a stop, an e-stop, a fault) the target freezes where it was and
// the display says so plainly: a target that kept cycling would invite the next step.

import { takeToken } from "/lib.js";

// 30 frames a second move the dots smoothly (the 3D view's rate); each frame more is a
// whole screen redrawn on a machine that may be the rig's.
const RATE_HZ = 30;
const TRAIL_S = 2.5; // about one stride of the target's path, fading
const RETRY_MS = 1000;
// The region drawn (metres, relative to the hip): an adult ankle's range in walking.
const BOX = { x0: -0.6, x1: 0.7, y0: -1.0, y1: -0.45 };
const GREEN = "#2fd46b";
const RED = "#ff4040";

const canvas = document.getElementById("view");
const note = document.getElementById("note");
const full = document.getElementById("full");
const context = canvas.getContext("2d");
const trail = [];
let latest = null;
let halt = null; // null while walking, else { title, detail } of the stop shown

/** Whether the subject should be stepping, from the frame's own state. */
function haltOf(frame) {
  if (!frame.rig_alive || frame.safety_state === "fault") {
    return { title: "Pause", detail: "Stand still. The therapist is checking the robot." };
  }
  if (frame.safety_state === "estop") return { title: "Stop", detail: "Stand still. The robot is stopped." };
  if (!frame.walking) return { title: "Stop", detail: "Stand still until the target moves again." };
  return null;
}

function resize() {
  const ratio = window.devicePixelRatio || 1;
  canvas.width = Math.round(canvas.clientWidth * ratio);
  canvas.height = Math.round(canvas.clientHeight * ratio);
  redraw();
}

function project() {
  const w = canvas.width;
  const h = canvas.height;
  const scale = 0.9 * Math.min(w / (BOX.x1 - BOX.x0), h / (BOX.y1 - BOX.y0));
  const cx = (BOX.x0 + BOX.x1) / 2;
  const cy = (BOX.y0 + BOX.y1) / 2;
  return ([x, y]) => [w / 2 + (x - cx) * scale, h / 2 - (y - cy) * scale];
}

function dot(at, radius, colour, ring) {
  context.beginPath();
  context.arc(at[0], at[1], radius, 0, 2 * Math.PI);
  if (ring) {
    context.lineWidth = radius / 3;
    context.strokeStyle = colour;
    context.stroke();
  } else {
    context.fillStyle = colour;
    context.fill();
  }
}

let drawing = false; // a redraw is requested for the next animation frame

/** Draw once, at the next animation frame: only a new telemetry frame (or a resize)
 * changes the picture, and the browser gives a hidden tab no animation frames. */
function redraw() {
  if (drawing) return;
  drawing = true;
  requestAnimationFrame(draw);
}

function draw() {
  drawing = false;
  const h = canvas.height;
  context.fillStyle = "#0b0f14";
  context.fillRect(0, 0, canvas.width, h);
  if (latest) {
    const at = project();
    const unit = Math.min(canvas.width, h) / 40;
    context.lineCap = "round";
    for (let i = 1; i < trail.length; i += 1) {
      context.globalAlpha = 0.5 * (i / trail.length);
      context.strokeStyle = GREEN;
      context.lineWidth = unit / 3;
      context.beginPath();
      context.moveTo(...at(trail[i - 1]));
      context.lineTo(...at(trail[i]));
      context.stroke();
    }
    context.globalAlpha = 1;
    const target = latest.ankle_target_m;
    const actual = latest.ankle_actual_m;
    if (!target.includes(null)) dot(at(target), 1.6 * unit, halt ? "#8a939e" : GREEN, true);
    if (!actual.includes(null)) dot(at(actual), 0.9 * unit, RED, false);
  }
  if (halt) {
    const size = Math.min(canvas.width, h) / 7;
    context.textAlign = "center";
    context.fillStyle = "#ffbf47";
    context.font = `700 ${size}px system-ui, sans-serif`;
    context.fillText(halt.title, canvas.width / 2, h * 0.22);
    context.fillStyle = "#cfd6df";
    context.font = `500 ${size / 3.2}px system-ui, sans-serif`;
    context.fillText(halt.detail, canvas.width / 2, h * 0.22 + size * 0.7);
  }
}

let socket = null; // the telemetry socket while one is open or opening
let retry = null;

function connect(token) {
  clearTimeout(retry);
  retry = null;
  // A display out of view (minimised, another tab in front) takes no telemetry: no one
  // follows it, and its machine may be the rig's. Shown again, it connects at once.
  if (socket !== null || document.hidden) return;
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const url = `${scheme}://${location.host}/api/telemetry?token=${encodeURIComponent(token)}&rate_hz=${RATE_HZ}&view=subject`;
  const ws = new WebSocket(url);
  socket = ws;
  let opened = false;
  ws.addEventListener("open", () => {
    opened = true;
    note.textContent = "";
  });
  ws.addEventListener("message", (event) => {
    if (socket !== ws) return; // a frame that was on its way when the display went out of view
    const frame = JSON.parse(event.data);
    halt = haltOf(frame);
    if (!halt && note.dataset.stale) {
      note.textContent = ""; // the stop this display asked for is over
      delete note.dataset.stale;
    }
    document.body.dataset.state = halt ? halt.title.toLowerCase() : "walking";
    // Stopped, the target stays where it was; only the subject's own ankle moves.
    const target = halt && latest ? latest.ankle_target_m : frame.ankle_target_m;
    latest = { ankle_target_m: target, ankle_actual_m: frame.ankle_actual_m };
    canvas.dataset.target = target.join(","); // the target drawn, in metres (read by tests)
    if (!halt && !target.includes(null)) trail.push(target);
    if (halt) trail.length = 0;
    while (trail.length > TRAIL_S * RATE_HZ) trail.shift();
    redraw();
  });
  ws.addEventListener("close", () => {
    if (socket !== ws) return; // closed on purpose: the display went out of view
    socket = null;
    // A refused token fails the handshake itself, so "never opened" is the hint to give.
    note.textContent = opened
      ? "Connection lost; reconnecting…"
      : "Cannot connect: is the server running, and was this display opened from the console? Retrying…";
    retry = setTimeout(() => connect(token), RETRY_MS);
  });
}

document.addEventListener("visibilitychange", () => {
  if (!token) return;
  if (!document.hidden) {
    connect(token);
    return;
  }
  clearTimeout(retry);
  retry = null;
  if (socket !== null) {
    const closing = socket;
    socket = null;
    closing.close(1000, "the display is out of view");
  }
  // What was drawn is stale by the time the display is seen again: it starts afresh.
  latest = null;
  trail.length = 0;
  redraw();
});

function toggleFullScreen() {
  if (document.fullscreenElement) document.exitFullscreen();
  else document.documentElement.requestFullscreen().catch(() => {});
}

full.addEventListener("click", toggleFullScreen);
canvas.addEventListener("dblclick", toggleFullScreen);
document.addEventListener("keydown", (event) => {
  if (event.key === "f") toggleFullScreen();
  // As in the console, Escape stops the robot (it also leaves full screen).
  if (event.key === "Escape" && token && !event.repeat) estop();
});

async function estop() {
  try {
    const response = await fetch("/api/estop", {
      method: "POST",
      headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json" },
      body: JSON.stringify({ cause: "operator: Escape key on the subject display" }),
    });
    note.textContent = response.ok ? "Stopped: the torque ramps to zero." : "E-STOP NOT CONFIRMED: use the hardware stop now";
    if (response.ok) note.dataset.stale = "1";
  } catch {
    note.textContent = "E-STOP NOT CONFIRMED: use the hardware stop now";
  }
}
document.addEventListener("fullscreenchange", () => { full.hidden = Boolean(document.fullscreenElement); });
window.addEventListener("resize", resize);

resize();
const token = takeToken();
if (token) connect(token);
else note.textContent = "Open this display from the console (the “Open subject display” button).";
