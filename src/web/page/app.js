// wiperd's live view. Server-sent events (/api/live) say when a new frame
// is written and carry the state; the pictures are then fetched as JPEGs.
// The page records what it shows in data- attributes (body, images, the
// events list), which the browser test reads.
"use strict";

const token = new URLSearchParams(location.search).get("token");
function url(path, params) {
  const q = new URLSearchParams(params || {});
  if (token) q.set("token", token);
  const s = q.toString();
  return s ? path + "?" + s : path;
}
const $ = (id) => document.getElementById(id);
const body = document.body;
const toggle = $("overlay-toggle");
let shown = "";
let lastStatus = null;
let eventsShown = null;

function text(id, value) { $(id).textContent = value; }
function upDown(id, part) {
  const el = $(id);
  el.textContent = part.source + (part.up ? " \u2014 up" : " \u2014 DOWN");
  el.className = part.up ? "up" : "down";
}
function fixed(v, digits) { return v === null || v === undefined ? "\u2013" : v.toFixed(digits); }

function loadImage(img, kind, id) {
  const next = new Image();
  next.onload = () => {
    img.src = next.src;
    img.dataset.frame = id;
    if (kind !== "glass") {
      body.dataset.loads = String(Number(body.dataset.loads || 0) + 1);
    }
  };
  next.src = url("api/frame/latest.jpg", { kind: kind, f: id });
}

function drawMovers(svg, frame) {
  svg.setAttribute("viewBox", "0 0 " + frame.width + " " + frame.height);
  svg.replaceChildren(...frame.movers.map(([x, y, w, h]) => {
    const r = document.createElementNS("http://www.w3.org/2000/svg", "rect");
    r.setAttribute("x", x); r.setAttribute("y", y);
    r.setAttribute("width", w); r.setAttribute("height", h);
    return r;
  }));
  svg.dataset.boxes = String(frame.movers.length);
}

function overlayOn() { return toggle.checked; }

function showOverlay() {
  const on = overlayOn();
  body.dataset.overlay = on ? "on" : "off";
  for (const frame of document.querySelectorAll(".frame")) {
    // The attribute, not the property: an <svg> has no `hidden` property.
    frame.querySelector(".glass").toggleAttribute("hidden", !on);
    frame.querySelector(".movers").toggleAttribute("hidden", !on);
  }
  if (on && lastStatus && lastStatus.frame) showFrameOverlay(lastStatus.frame);
}

function showFrameOverlay(frame) {
  for (const el of document.querySelectorAll(".frame")) {
    const glass = el.querySelector(".glass");
    if (glass.dataset.frame !== frame.id) loadImage(glass, "glass", frame.id);
    drawMovers(el.querySelector(".movers"), frame);
  }
}

function update(s) {
  lastStatus = s;
  body.dataset.state = "live";
  upDown("camera", s.camera);
  upDown("pan", s.pan_unit);
  text("fps", fixed(s.fps, 1));
  text("captured", s.counts.captured);
  text("dropped", s.counts.dropped);
  body.dataset.dropped = String(s.counts.dropped);
  if (s.events && s.events.latest !== eventsShown) {
    eventsShown = s.events.latest;
    refreshEvents();
  }
  const f = s.frame;
  if (!f) return;
  // With output.save = "events" most frames are shown but not saved (one
  // in the pre-roll may be saved a few frames later): say which one is.
  const newest = s.newest_saved;
  const onDisk = f.file ? "" : " \u2014 not saved" + (newest
    ? "; newest saved: " + newest.id + (newest.saved ? " (" + newest.saved + ")" : "")
    : " yet");
  body.dataset.saved = f.file ? f.id : (newest ? newest.id : "");
  text("frame-id", f.id + (f.restored ? "" : " (unrestored: " + (f.reason || "?") + ")") + onDisk);
  text("pan-angle", fixed(f.estimated_pan_deg, 2) + "\u00b0 / " + fixed(f.commanded_pan_deg, 2) + "\u00b0");
  if (s.lens && s.lens.coverage !== null) {
    text("coverage-now", (100 * s.lens.coverage).toFixed(1) + " %");
  }
  text("cleaning", s.lens && s.lens.needs_cleaning ? "\u2014 needs cleaning" : "");
  if (f.id !== shown) {
    shown = f.id;
    body.dataset.frame = f.id;
    loadImage($("restored"), "restored", f.id);
    loadImage($("raw"), "raw", f.id);
    if (overlayOn()) showFrameOverlay(f);
  }
}

function drawCoverage(history) {
  const svg = $("coverage");
  const now = Date.now() / 1000;
  const from = now - 24 * 3600;
  const points = history.filter(([t]) => t >= from);
  const top = Math.max(0.05, ...points.map(([, c]) => c));
  const xy = ([t, c]) => [300 * (t - from) / (24 * 3600), 80 - 78 * c / top];
  const ns = "http://www.w3.org/2000/svg";
  const line = document.createElementNS(ns, "polyline");
  line.setAttribute("points", points.map((p) => xy(p).join(",")).join(" "));
  const children = [line];
  if (points.length) {
    const [x, y] = xy(points[points.length - 1]);
    const dot = document.createElementNS(ns, "circle");
    dot.setAttribute("cx", x); dot.setAttribute("cy", y); dot.setAttribute("r", 3.5);
    children.push(dot);
  }
  svg.replaceChildren(...children);
  svg.dataset.points = String(points.length);
}

function clock(unix) {
  return new Date(unix * 1000).toLocaleTimeString([], { hour12: false });
}

async function refreshEvents() {
  let list;
  try {
    const r = await fetch(url("api/events", { limit: 10 }));
    if (!r.ok) return;
    list = (await r.json()).events;
  } catch (e) { return; }
  const ol = $("events");
  ol.replaceChildren(...list.map((e) => {
    const li = document.createElement("li");
    li.dataset.id = e.id;
    if (e.snapshot_url) {
      const img = document.createElement("img");
      img.alt = "snapshot of event " + e.id;
      img.src = url(e.snapshot_url);
      li.append(img);
    }
    const what = document.createElement("div");
    const label = document.createElement("div");
    label.textContent = e.label + " — " + e.frames + " frames" + (e.end_time ? "" : " (ongoing)");
    const when = document.createElement("div");
    when.className = "when";
    when.textContent = clock(e.start_time) + (e.end_time ? " – " + clock(e.end_time) : "");
    what.append(label, when);
    li.append(what);
    return li;
  }));
  ol.dataset.count = String(list.length);
}

async function refreshHistory() {
  try {
    const r = await fetch(url("api/status"));
    if (r.ok) drawCoverage((await r.json()).coverage_history);
  } catch (e) { /* the live stream shows the connection state */ }
}

function connect() {
  const conn = $("conn");
  const live = new EventSource(url("api/live"));
  live.addEventListener("status", (e) => {
    conn.textContent = "live"; conn.className = "badge ok";
    update(JSON.parse(e.data));
  });
  live.onerror = () => { conn.textContent = "reconnecting"; conn.className = "badge bad"; };
}

toggle.addEventListener("change", showOverlay);
showOverlay();
connect();
refreshHistory();
setInterval(refreshHistory, 60 * 1000);
