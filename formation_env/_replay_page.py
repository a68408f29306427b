"""The page of :mod:`formation_env.replay`: HTML, CSS and script in one string, no network.

Two named placeholders are replaced: :data:`TITLE_PLACEHOLDER` (the escaped title) and
:data:`DATA_PLACEHOLDER` (the recording as JSON, :func:`formation_env.replay.page_data`).
The scene is drawn on a canvas with a perspective projection written here (no library):
camera yaw and pitch about the scene's centre, drag to rotate, wheel to zoom.
"""

TITLE_PLACEHOLDER = "__FORMATION_TITLE__"
DATA_PLACEHOLDER = "/*__FORMATION_DATA__*/null"

PAGE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<link rel="icon" href="data:,">
<title>__FORMATION_TITLE__</title>
<style>
  body { font-family: system-ui, sans-serif; margin: 12px; color: #222; background: #fafafa; }
  h1 { font-size: 16px; font-weight: 600; margin: 0 0 8px 0; }
  #main { display: flex; flex-wrap: wrap; gap: 12px; align-items: flex-start; }
  #scene { width: 640px; height: 520px; background: #fff; border: 1px solid #ccc;
           cursor: grab; touch-action: none; }
  #scene:active { cursor: grabbing; }
  #side { display: flex; flex-direction: column; gap: 8px; }
  svg.chart { width: 400px; height: 220px; background: #fff; border: 1px solid #ccc; }
  svg.chart text { font-size: 11px; fill: #333; }
  #controls { display: flex; gap: 10px; align-items: center; margin-top: 8px; width: 640px; }
  #slider { flex: 1; }
  #time { font-variant-numeric: tabular-nums; min-width: 170px; }
  .legend { font-size: 12px; color: #444; }
  .sw { display: inline-block; width: 10px; height: 10px; border-radius: 5px;
        margin: 0 3px 0 10px; vertical-align: middle; }
</style>
</head>
<body>
<h1 id="title">__FORMATION_TITLE__</h1>
<div id="main">
  <div>
    <canvas id="scene" width="640" height="520" aria-label="formation in 3D"></canvas>
    <div id="controls">
      <button id="play" type="button">Play</button>
      <input id="slider" type="range" min="0" max="0" value="0" step="1" aria-label="time">
      <select id="speed" aria-label="speed">
        <option value="0.25">0.25x</option><option value="1" selected>1x</option>
        <option value="4">4x</option><option value="10">10x</option>
      </select>
      <span id="time"></span>
    </div>
    <div class="legend">
      <span class="sw" style="background:#1f77b4"></span>planar agent (z = 0)
      <span class="sw" style="background:#ff7f0e"></span>free agent
      <span class="sw" style="background:#2ca02c"></span>|e|/d = 0
      <span class="sw" style="background:#e8c81a"></span><span id="half"></span>
      <span class="sw" style="background:#d62728"></span><span id="full"></span>
      &nbsp; drag: rotate, wheel: zoom
    </div>
  </div>
  <div id="side">
    <svg id="errchart" class="chart" viewBox="0 0 400 220"></svg>
    <svg id="energychart" class="chart" viewBox="0 0 400 220"></svg>
  </div>
</div>
<script>
"use strict";
const DATA = /*__FORMATION_DATA__*/null;
(function () {
  const T = DATA.t.length, N = DATA.names.length, E = DATA.edges.length;
  const canvas = document.getElementById("scene");
  const ctx = canvas.getContext("2d");
  const slider = document.getElementById("slider");
  const playBtn = document.getElementById("play");
  const timeLabel = document.getElementById("time");
  const speedSel = document.getElementById("speed");
  slider.max = String(T - 1);
  const pct = (x) => (100 * x).toFixed(0) + " %";
  document.getElementById("half").textContent = pct(DATA.colourScale / 2);
  document.getElementById("full").textContent = pct(DATA.colourScale) + " and more";

  // --- the scene's centre and radius over the whole episode -------------------------------
  let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const frame of DATA.q) for (const p of frame) for (let c = 0; c < 3; c++) {
    lo[c] = Math.min(lo[c], p[c]); hi[c] = Math.max(hi[c], p[c]);
  }
  lo[2] = Math.min(lo[2], 0); hi[2] = Math.max(hi[2], 0);  // the plane z = 0 is in view
  const centre = [0, 1, 2].map((c) => (lo[c] + hi[c]) / 2);
  const radius = Math.max(1e-6, 0.5 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]));

  const cam = { yaw: -0.7, pitch: 0.45, zoom: 1.0 };
  let frame = 0, playing = false, lastTick = null, markers = [];

  function project(p, w, h) {
    const x = p[0] - centre[0], y = p[1] - centre[1], z = p[2] - centre[2];
    const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw);
    const x1 = x * cy - y * sy, y1 = x * sy + y * cy;
    const cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
    const up = z * cp - y1 * sp, depth = y1 * cp + z * sp;
    const D = 4 * radius, f = D / Math.max(D + depth, 1e-3 * D);
    const s = 0.42 * Math.min(w, h) / radius * cam.zoom * f;
    return [w / 2 + s * x1, h / 2 - s * up, depth];
  }

  function edgeColour(rel) {
    const s = Math.min(Math.max(rel / DATA.colourScale, 0), 1);
    const green = [44, 160, 44], yellow = [232, 200, 26], red = [214, 39, 40];
    const [a, b, u] = s < 0.5 ? [green, yellow, s * 2] : [yellow, red, (s - 0.5) * 2];
    const c = a.map((v, i) => Math.round(v + (b[i] - v) * u));
    return "rgb(" + c.join(",") + ")";
  }

  function niceStep(span) {
    const raw = span / 8, p = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
    return 10 * p;
  }

  function sizeCanvas() {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
    }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return [w, h];
  }

  function drawScene() {
    const [w, h] = sizeCanvas();
    ctx.clearRect(0, 0, w, h);
    const q = DATA.q[frame];
    // the plane z = 0: a grid over the x, y extent of the episode
    const step = niceStep(Math.max(hi[0] - lo[0], hi[1] - lo[1], 1e-6));
    const gx0 = Math.floor((lo[0] - step) / step) * step, gx1 = Math.ceil((hi[0] + step) / step) * step;
    const gy0 = Math.floor((lo[1] - step) / step) * step, gy1 = Math.ceil((hi[1] + step) / step) * step;
    ctx.lineWidth = 1;
    ctx.strokeStyle = "rgba(31,119,180,0.18)";
    ctx.beginPath();
    for (let x = gx0; x <= gx1 + 1e-9; x += step) {
      const a = project([x, gy0, 0], w, h), b = project([x, gy1, 0], w, h);
      ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
    }
    for (let y = gy0; y <= gy1 + 1e-9; y += step) {
      const a = project([gx0, y, 0], w, h), b = project([gx1, y, 0], w, h);
      ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
    }
    ctx.stroke();
    const corners = [[gx0, gy0, 0], [gx1, gy0, 0], [gx1, gy1, 0], [gx0, gy1, 0]].map((p) => project(p, w, h));
    ctx.fillStyle = "rgba(31,119,180,0.05)";
    ctx.beginPath();
    corners.forEach((c, i) => (i ? ctx.lineTo(c[0], c[1]) : ctx.moveTo(c[0], c[1])));
    ctx.closePath(); ctx.fill();
    ctx.fillStyle = "#5a7fa8"; ctx.font = "11px sans-serif";
    ctx.fillText("z = 0", corners[1][0] + 4, corners[1][1]);
    // the axes at the origin
    const o = project([0, 0, 0], w, h), axes = [["x", [step, 0, 0], "#c44"], ["y", [0, step, 0], "#4a4"],
                                                  ["z", [0, 0, step], "#44c"]];
    for (const [name, v, col] of axes) {
      const p = project(v, w, h);
      ctx.strokeStyle = col; ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.moveTo(o[0], o[1]); ctx.lineTo(p[0], p[1]); ctx.stroke();
      ctx.fillStyle = col; ctx.fillText(name, p[0] + 3, p[1] - 3);
    }
    const pts = q.map((p) => project(p, w, h));
    // free agents: a drop line to the plane
    ctx.setLineDash([3, 3]); ctx.strokeStyle = "rgba(255,127,14,0.5)"; ctx.lineWidth = 1;
    for (let i = 0; i < N; i++) if (!DATA.planar[i]) {
      const g = project([q[i][0], q[i][1], 0], w, h);
      ctx.beginPath(); ctx.moveTo(pts[i][0], pts[i][1]); ctx.lineTo(g[0], g[1]); ctx.stroke();
    }
    ctx.setLineDash([]);
    // edges, coloured by |e_k| / d_k
    ctx.lineWidth = 3;
    const err = DATA.err[frame];
    for (let k = 0; k < E; k++) {
      const [i, j] = DATA.edges[k], e = err[k];
      ctx.strokeStyle = e === null ? "#888" : edgeColour(Math.abs(e) / DATA.d[k]);
      ctx.beginPath(); ctx.moveTo(pts[i][0], pts[i][1]); ctx.lineTo(pts[j][0], pts[j][1]); ctx.stroke();
    }
    // agents, far ones first
    const order = [...Array(N).keys()].sort((a, b) => pts[b][2] - pts[a][2]);
    markers = new Array(N);
    for (const i of order) {
      const [x, y] = pts[i];
      ctx.beginPath(); ctx.arc(x, y, 7, 0, 2 * Math.PI);
      ctx.fillStyle = DATA.planar[i] ? "#1f77b4" : "#ff7f0e"; ctx.fill();
      ctx.lineWidth = 1.5; ctx.strokeStyle = "#fff"; ctx.stroke();
      if (N <= 24) { ctx.fillStyle = "#222"; ctx.fillText(DATA.names[i], x + 9, y - 8); }
      markers[i] = { name: DATA.names[i], x: x, y: y, planar: DATA.planar[i] };
    }
    canvas.dataset.frame = String(frame);
    canvas.dataset.markers = String(N);
  }

  // --- curves ---------------------------------------------------------------------------------
  const SVGNS = "http://www.w3.org/2000/svg";
  const maxErr = DATA.err.map((row) => row.reduce((m, e) => (e === null ? m : Math.max(m, Math.abs(e))), 0));
  function fmt(v) { return Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-2 && v !== 0) ? v.toExponential(1) : v.toFixed(2); }
  function chart(svg, title, unit, series, log) {
    // log: a log10 axis over the positive values (a distance error spans decades)
    const W = 400, H = 220, L = 56, R = 10, Tp = 22, B = 30;
    const tr = log ? (v) => (v > 0 ? Math.log10(v) : null) : (v) => v;
    let ymin = Infinity, ymax = -Infinity;
    for (const s of series) for (const v of s.values) {
      const y = v === null ? null : tr(v);
      if (y !== null) { ymin = Math.min(ymin, y); ymax = Math.max(ymax, y); }
    }
    if (!isFinite(ymin)) { ymin = 0; ymax = 1; }
    if (ymax - ymin < 1e-12) { ymax = ymin + 1; }
    const label = log ? (y) => fmt(Math.pow(10, y)) : fmt;
    const t0 = DATA.t[0], t1 = DATA.t[T - 1] > t0 ? DATA.t[T - 1] : t0 + 1;
    const X = (t) => L + (W - L - R) * (t - t0) / (t1 - t0);
    const Y = (v) => H - B - (H - B - Tp) * (tr(v) - ymin) / (ymax - ymin);
    const el = (name, attrs, text) => {
      const e = document.createElementNS(SVGNS, name);
      for (const k in attrs) e.setAttribute(k, attrs[k]);
      if (text !== undefined) e.textContent = text;
      svg.appendChild(e); return e;
    };
    el("text", { x: L, y: 14 }, title);
    el("line", { x1: L, y1: H - B, x2: W - R, y2: H - B, stroke: "#999" });
    el("line", { x1: L, y1: Tp, x2: L, y2: H - B, stroke: "#999" });
    el("text", { x: 4, y: Tp + 8 }, label(ymax));
    el("text", { x: 4, y: H - B }, label(ymin));
    el("text", { x: 4, y: (Tp + H - B) / 2 }, unit + (log ? " (log)" : ""));
    el("text", { x: L, y: H - 10 }, fmt(t0) + " s");
    el("text", { x: W - R - 40, y: H - 10 }, fmt(t1) + " s");
    let lx = L + 150;
    for (const s of series) {
      const pts = [];
      s.values.forEach((v, k) => {
        if (v !== null && tr(v) !== null) pts.push(X(DATA.t[k]).toFixed(1) + "," + Y(v).toFixed(1));
      });
      el("polyline", { points: pts.join(" "), fill: "none", stroke: s.colour, "stroke-width": 1.5 });
      el("line", { x1: lx, y1: 10, x2: lx + 14, y2: 10, stroke: s.colour, "stroke-width": 2 });
      el("text", { x: lx + 18, y: 14 }, s.name); lx += 24 + 7 * s.name.length;
    }
    const cursor = el("line", { x1: L, y1: Tp, x2: L, y2: H - B, stroke: "#d62728", "stroke-dasharray": "4 3" });
    return (k) => { const x = X(DATA.t[k]); cursor.setAttribute("x1", x); cursor.setAttribute("x2", x); };
  }
  const cursors = [chart(document.getElementById("errchart"), "distance error", "m",
                         [{ name: "max_k |e_k|", values: maxErr, colour: "#d62728" }], true)];
  const energy = [];
  if (DATA.V) energy.push({ name: "V", values: DATA.V, colour: "#1f77b4" });
  if (DATA.H) energy.push({ name: "H", values: DATA.H, colour: "#9467bd" });
  cursors.push(chart(document.getElementById("energychart"),
                     energy.length ? "energy" : "energy (not recorded)", "J", energy, false));

  // --- time ---------------------------------------------------------------------------------
  function setFrame(k) {
    frame = Math.min(Math.max(Math.round(k), 0), T - 1);
    slider.value = String(frame);
    timeLabel.textContent = "t = " + DATA.t[frame].toFixed(2) + " s, max |e| = " + fmt(maxErr[frame]) + " m";
    for (const c of cursors) c(frame);
    drawScene();
  }
  function tick(now) {
    if (!playing) return;
    if (lastTick !== null) {
      const target = DATA.t[frame] + (now - lastTick) / 1000 * Number(speedSel.value);
      let k = frame;
      while (k < T - 1 && DATA.t[k + 1] <= target) k++;
      if (k !== frame) { setFrame(k); lastTick = now; }
      if (frame >= T - 1) { pause(); return; }
    } else { lastTick = now; }
    requestAnimationFrame(tick);
  }
  function play() {
    if (frame >= T - 1) setFrame(0);
    playing = true; lastTick = null; playBtn.textContent = "Pause";
    requestAnimationFrame(tick);
  }
  function pause() { playing = false; playBtn.textContent = "Play"; }
  playBtn.addEventListener("click", () => (playing ? pause() : play()));
  slider.addEventListener("input", () => setFrame(Number(slider.value)));

  // --- camera -------------------------------------------------------------------------------
  function rotate(dyaw, dpitch) {
    cam.yaw += dyaw;
    cam.pitch = Math.min(Math.max(cam.pitch + dpitch, -1.55), 1.55);
    drawScene();
  }
  function zoom(factor) { cam.zoom = Math.min(Math.max(cam.zoom * factor, 0.1), 20); drawScene(); }
  let drag = null;
  canvas.addEventListener("pointerdown", (ev) => {
    drag = [ev.clientX, ev.clientY];
    canvas.setPointerCapture(ev.pointerId);
  });
  canvas.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    rotate((ev.clientX - drag[0]) * 0.01, (ev.clientY - drag[1]) * 0.01);
    drag = [ev.clientX, ev.clientY];
  });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    zoom(Math.exp(-ev.deltaY * 0.001));
  }, { passive: false });
  window.addEventListener("resize", drawScene);

  window.formationViewer = {
    state: () => ({ frame: frame, frames: T, t: DATA.t[frame], playing: playing,
                    camera: { yaw: cam.yaw, pitch: cam.pitch, zoom: cam.zoom },
                    markers: markers.map((m) => Object.assign({}, m)) }),
    setFrame: setFrame, play: play, pause: pause, rotate: rotate, zoom: zoom,
  };
  setFrame(0);
})();
</script>
</body>
</html>
"""
