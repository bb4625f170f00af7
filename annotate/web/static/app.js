// hcdata annotate: browser side. Plain JS, no build step. The server owns all state
// (prompts, undo history, label maps); every action is one POST that returns the view's state.
// Everything shown comes from data (scan ids, view names, error messages): it is inserted as
// text (textContent, DOM nodes), never as HTML.
"use strict";

const KEYS = "1234567890qwertyuiopasdfghjk"; // class shortcuts, in class-id order (28)
const $ = (id) => document.getElementById(id);
const HATCH = [255, 0, 200]; // unlabelled pixels: magenta stripes (Background stays clear)
const PREVIEW_MS = 180; // hover preview debounce

const ui = {
  scans: [], scan: null, session: null, api: "", view: null, state: null,
  cls: Number(localStorage.getItem("hc.class") ?? 21), // sticky current class
  object: 0, tool: "point", images: {}, labels: null,
  layers: { overlay: null, lines: null, review: null, preview: null },
  stroke: null, box: null, pan: null, spaceDown: false,
  zoom: { s: 1, tx: 0, ty: 0 }, // screen = image * s + t (canvas pixels)
  queue: Promise.resolve(), pending: [], // clicks are queued, never dropped
  review: false, reviewData: null, showFused: false, regionIndex: -1,
  hover: null, hoverTimer: 0, hoverSeq: 0,
};

function text(tag, content, cls) {
  const n = document.createElement(tag);
  n.textContent = content;
  if (cls) n.className = cls;
  return n;
}

async function call(method, path, body) {
  const opt = { method, headers: {} };
  if (body !== undefined) {
    opt.headers["Content-Type"] = "application/json";
    opt.body = JSON.stringify(body);
  }
  const r = await fetch(ui.api + path, opt);
  const data = await r.json();
  if (!r.ok) throw new Error(data.error || r.statusText);
  return data;
}

function status(msg, err) {
  const s = $("status");
  s.textContent = msg;
  s.className = err ? "err" : "";
}

function act(method, path, body, after) {
  // Server actions run one after another in the order they were made: a click made while an
  // earlier one is in flight waits its turn instead of being dropped.
  const view = ui.view;
  const run = async () => {
    try {
      const t0 = performance.now();
      const st = await call(method, path, body);
      if (st.labels !== undefined && st.view === ui.view) await setState(st);
      if (after) after(st, view);
      else status(`saved · ${Math.round(performance.now() - t0)} ms`);
      return st;
    } catch (e) {
      status(e.message, true);
      return null;
    }
  };
  const p = ui.queue.then(run);
  ui.queue = p.then(() => null);
  return p;
}

// ------------------------------------------------------------------ setup
async function init() {
  try {
    const ws = await (await fetch("/api/workspace")).json();
    ui.scans = ws.scans;
    const sel = $("scans");
    for (const id of ws.scans) sel.appendChild(text("option", id)).value = id;
    sel.onchange = () => openScan(sel.value);
    bindEvents();
    await openScan(ws.first || ws.scans[0]);
  } catch (e) {
    status(`cannot load the session: ${e.message}`, true);
  }
}

async function openScan(id) {
  await ui.queue;
  ui.scan = id;
  ui.api = `/api/scan/${encodeURIComponent(id)}`;
  ui.images = {};
  ui.state = null;
  $("scans").value = id;
  const info = await call("GET", "/session");
  ui.session = info;
  $("scan").textContent = `scan ${info.scan_id}`;
  const eng = $("engine");
  // The banner says which engine runs and why (an installed model, given files, the fallback).
  const fallback = info.engine.family === "classical" && (info.engine.source || "").startsWith("fallback");
  eng.textContent = `engine: ${info.engine.name}` + (fallback ? " · no model installed: hcdata models get mobile-sam" : "");
  eng.title = `segmentation engine in use: ${info.engine.source || info.engine.name}`;
  eng.classList.toggle("classical", info.engine.family === "classical");
  if (info.defaults) $("lift").checked = info.defaults.carry === "lift"; // one default everywhere
  buildPalette();
  buildStrip();
  setClass(ui.cls);
  pollProgress();
  await showView(info.views[0].name);
}

function buildPalette() {
  const ol = $("palette");
  ol.replaceChildren();
  for (const c of ui.session.classes) {
    const li = document.createElement("li");
    li.dataset.cls = c.id;
    const sw = document.createElement("i");
    sw.style.background = `rgb(${c.color.join(",")})`;
    li.append(sw, text("span", c.name), text("kbd", KEYS[c.id]));
    li.onclick = () => setClass(c.id);
    ol.appendChild(li);
  }
  filterPalette();
}

function buildStrip() {
  const strip = $("strip");
  strip.replaceChildren();
  for (const v of ui.session.views) {
    const d = document.createElement("div");
    d.className = "thumb" + (v.done ? " done" : "");
    d.dataset.view = v.name;
    const img = document.createElement("img");
    img.alt = v.name;
    img.src = `${ui.api}/view/${encodeURIComponent(v.name)}/image.png`;
    const bar = document.createElement("b");
    bar.className = "bar";
    d.append(img, text("span", v.name, "name"), text("span", "", "pct"), bar);
    d.onclick = () => showView(v.name);
    strip.appendChild(d);
  }
}

async function pollProgress() {
  try {
    const info = await call("GET", "/session");
    const p = info.progress;
    ui.ready = new Set(p.ready || []);
    $("progress").textContent = p.error ? `encoder error: ${p.error}` :
      (p.encoded < p.total ? `encoding ${p.encoding || ""} (${p.encoded}/${p.total} ready)` : `encoded ${p.total}/${p.total}`);
    if (p.encoded < p.total && !p.error) setTimeout(pollProgress, 700);
  } catch (e) {
    setTimeout(pollProgress, 2000);
  }
}

// ------------------------------------------------------------------ views and drawing
async function showView(name) {
  ui.view = name;
  ui.regionIndex = -1;
  ui.reviewData = null;
  ui.layers.preview = null;
  for (const t of document.querySelectorAll("#strip .thumb")) t.classList.toggle("on", t.dataset.view === name);
  if (!ui.images[name]) {
    const img = new Image();
    img.src = `${ui.api}/view/${encodeURIComponent(name)}/image.png`;
    await img.decode();
    ui.images[name] = img;
  }
  const first = !ui.state || ui.state.width !== ui.images[name].width;
  const st = await act("GET", `/view/${encodeURIComponent(name)}/state`, undefined, () => status(name));
  if (st && first) fit();
  act("GET", "/overview", undefined, (o) => { if (o) showOverview(o.views); });
  if (ui.review) await loadReview();
  draw();
}

async function inflate(b64) {
  // Label maps come as base64(zlib(uint8 H×W)): exact class ids, a few KB per view.
  const bin = atob(b64);
  const z = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) z[i] = bin.charCodeAt(i);
  const stream = new Blob([z]).stream().pipeThrough(new DecompressionStream("deflate"));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

async function setState(st) {
  const lab = await inflate(st.labels);
  if (st.view !== ui.view) return;
  if (st.encoded && ui.ready) ui.ready.add(st.view);
  ui.state = st;
  ui.labels = lab;
  buildLayers();
  showOverview(st.views);
  $("done").textContent = st.done ? "Reopen view" : "Mark done";
  $("done").classList.toggle("on", st.done);
  $("undo").textContent = `Undo (${st.undo})`;
  $("redo").textContent = `Redo (${st.redo})`;
  const left = st.unlabelled.reduce((a, r) => a + r.n, 0);
  $("todo").textContent = st.unlabelled.length ?
    `${st.unlabelled.length} unlabelled regions, ${left} px (Tab: next)` : "no unlabelled pixels";
  listPoints();
  draw();
}

function showOverview(views) {
  // The strip is the scan overview: labelled share and done state per view, n/N done.
  let done = 0;
  for (const t of document.querySelectorAll("#strip .thumb")) {
    const v = views[t.dataset.view];
    if (!v) continue;
    t.classList.toggle("done", v.done);
    if (v.done) done++;
    if (v.labelled === null) continue; // being recomputed (propagated edit): keep the last value
    t.querySelector(".pct").textContent = `${Math.round(100 * v.labelled)}%`;
    t.querySelector(".bar").style.width = `${Math.round(100 * v.labelled)}%`;
  }
  $("overview").textContent = `${done}/${Object.keys(views).length} done`;
}

function layerCanvas(w, h, fill) {
  const img = new ImageData(w, h);
  fill(img.data);
  const oc = document.createElement("canvas");
  oc.width = w; oc.height = h;
  oc.getContext("2d").putImageData(img, 0, 0);
  return oc;
}

function buildLayers() {
  const { width: w, height: h } = ui.state;
  const pal = ui.session.classes.map((c) => c.color);
  const src = ui.showFused && ui.reviewData ? ui.reviewData.fused : ui.labels;
  ui.layers.overlay = layerCanvas(w, h, (d) => {
    for (let i = 0; i < w * h; i++) {
      const k = src[i];
      if (k === 255 || k === 0) continue; // drawn by the lines layer / left clear
      const col = pal[k];
      d[4 * i] = col[0]; d[4 * i + 1] = col[1]; d[4 * i + 2] = col[2]; d[4 * i + 3] = 255;
    }
  });
  // Outlines (class boundaries) and unlabelled hatching, at full strength whatever the opacity.
  ui.layers.lines = layerCanvas(w, h, (d) => {
    for (let y = 0; y < h; y++) {
      for (let x = 0; x < w; x++) {
        const i = y * w + x, k = src[i];
        if (k === 255) {
          if ((x + y) % 4 < 2) { d[4 * i] = HATCH[0]; d[4 * i + 1] = HATCH[1]; d[4 * i + 2] = HATCH[2]; d[4 * i + 3] = 255; }
          continue;
        }
        const edge = (x + 1 < w && src[i + 1] !== k) || (y + 1 < h && src[i + w] !== k) ||
                     (x > 0 && src[i - 1] !== k) || (y > 0 && src[i - w] !== k);
        if (edge && k !== 0) { d[4 * i] = 10; d[4 * i + 1] = 10; d[4 * i + 2] = 10; d[4 * i + 3] = 230; }
      }
    }
  });
}

function fit() {
  const c = $("canvas");
  const r = c.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  c.width = Math.max(64, Math.round(r.width * dpr));
  c.height = Math.max(64, Math.round(r.height * dpr));
  if (!ui.state) return;
  const s = Math.min(c.width / ui.state.width, c.height / ui.state.height);
  ui.zoom = { s, tx: (c.width - ui.state.width * s) / 2, ty: (c.height - ui.state.height * s) / 2 };
  draw();
}

function zoomAt(cx, cy, factor) {
  // Zoom around a canvas point: the image pixel under it stays put.
  const z = ui.zoom, s = Math.min(Math.max(z.s * factor, 0.1), 64);
  const ix = (cx - z.tx) / z.s, iy = (cy - z.ty) / z.s;
  ui.zoom = { s, tx: cx - ix * s, ty: cy - iy * s };
  draw();
}

function focusBox(x, y, w, h) {
  const c = $("canvas");
  const s = Math.min(Math.min(c.width / (w + 16), c.height / (h + 16)), 16);
  ui.zoom = { s, tx: c.width / 2 - (x + w / 2) * s, ty: c.height / 2 - (y + h / 2) * s };
  draw();
}

function draw() {
  const c = $("canvas"), g = c.getContext("2d");
  g.setTransform(1, 0, 0, 1, 0, 0);
  g.clearRect(0, 0, c.width, c.height);
  if (!ui.state) return;
  const z = ui.zoom;
  g.imageSmoothingEnabled = false; // crisp pixels when zoomed
  g.setTransform(z.s, 0, 0, z.s, z.tx, z.ty);
  const img = ui.images[ui.view];
  if (img) g.drawImage(img, 0, 0);
  const L = ui.layers;
  if (L.overlay) {
    g.globalAlpha = $("opacity").value / 100;
    g.drawImage(L.overlay, 0, 0);
    g.globalAlpha = 1;
    g.drawImage(L.lines, 0, 0);
  }
  if (ui.review && L.review) g.drawImage(L.review, 0, 0);
  if (L.preview) { g.globalAlpha = 0.5; g.drawImage(L.preview, 0, 0); g.globalAlpha = 1; }
  g.setTransform(1, 0, 0, 1, 0, 0);
  // Prompts at a fixed screen size: zooming in uncovers the fingers under them.
  const r = 4 * (window.devicePixelRatio || 1);
  const pts = ui.state.points.concat(ui.pending.filter((p) => p.view === ui.view));
  for (const p of pts) {
    if (p.lift) continue; // a lifted mask has no point of its own (listed in the panel)
    if (p.box) {
      const [x0, y0] = toCanvas(p.box[0], p.box[1]), [x1, y1] = toCanvas(p.box[2], p.box[3]);
      g.strokeStyle = p.pending ? "#aaa" : "#2f2";
      g.lineWidth = 2;
      g.strokeRect(x0, y0, x1 - x0, y1 - y0);
      continue;
    }
    const [x, y] = toCanvas(p.x, p.y);
    g.beginPath();
    g.arc(x, y, r, 0, 2 * Math.PI);
    g.lineWidth = 1.5;
    if (p.pending) { g.fillStyle = "#bbb"; g.fill(); continue; }
    g.fillStyle = p.positive ? "#2f2" : "#f33";
    g.strokeStyle = p.from ? (p.positive ? "#2f2" : "#f33") : "#000";
    if (p.from) g.stroke(); // hollow: propagated
    else { g.fill(); g.stroke(); }
  }
  if (ui.stroke) {
    g.strokeStyle = ui.tool === "eraser" ? "rgba(255,255,255,.6)" : `rgba(${ui.session.classes[ui.cls].color},.8)`;
    g.lineWidth = 2 * ui.stroke.radius * z.s;
    g.lineCap = g.lineJoin = "round";
    g.beginPath();
    ui.stroke.points.forEach(([x, y], i) => {
      const [cx, cy] = toCanvas(x, y);
      if (i) g.lineTo(cx, cy); else g.moveTo(cx, cy);
    });
    if (ui.stroke.points.length === 1) { const [cx, cy] = toCanvas(...ui.stroke.points[0]); g.lineTo(cx + 0.01, cy); }
    g.stroke();
  }
  if (ui.box) {
    const [x0, y0] = toCanvas(ui.box.x0, ui.box.y0), [x1, y1] = toCanvas(ui.box.x1, ui.box.y1);
    g.setLineDash([5, 4]); g.strokeStyle = "#ff0"; g.lineWidth = 1.5;
    g.strokeRect(x0, y0, x1 - x0, y1 - y0);
    g.setLineDash([]);
  }
}

function toCanvas(x, y) {
  const z = ui.zoom;
  return [x * z.s + z.tx, y * z.s + z.ty];
}

// For tests and tools: where image point (x, y) is on the page, and what is drawn there.
ui.toClient = (x, y) => {
  const c = $("canvas"), r = c.getBoundingClientRect(), [cx, cy] = toCanvas(x, y);
  return [r.left + cx * r.width / c.width, r.top + cy * r.height / c.height];
};
ui.drawnAt = (x, y) => {
  const [cx, cy] = toCanvas(x, y);
  return Array.from($("canvas").getContext("2d").getImageData(Math.floor(cx), Math.floor(cy), 1, 1).data.slice(0, 3));
};

function listPoints() {
  const ul = $("points");
  ul.replaceChildren();
  const names = ui.session.classes.map((c) => c.name);
  for (const p of ui.state.points) {
    const li = document.createElement("li");
    li.className = p.from ? "prop" : "";
    li.dataset.id = p.id;
    const what = p.lift ? `mask lifted from ${p.lift.view}` :
      p.box ? `box ${p.box.map((v) => v.toFixed(0)).join(",")}` :
      `${p.positive ? "+" : "−"} (${p.x.toFixed(0)}, ${p.y.toFixed(0)})`;
    li.appendChild(text("span", `${names[p.class]}${p.object ? " #" + p.object : ""} ${what}` +
      (p.from && !p.lift ? ` from ${p.from.view}` : "")));
    const b = text("button", "×");
    b.title = p.from ? "drop this propagated point" : "delete this point (and its propagated copies)";
    b.onclick = () => act("POST", `/view/${ui.view}/delete`, { id: p.id });
    li.appendChild(b);
    ul.appendChild(li);
  }
  const objs = ui.state.objects.map((o) => `${names[o.class]}: mask ${o.choice + 1}/${o.n}`);
  $("current").textContent = `class: ${names[ui.cls]}${ui.object ? " (object " + ui.object + ")" : ""}` +
    (objs.length ? ` · ${objs.join(" · ")}` : "");
}

// ------------------------------------------------------------------ review (fused labels)
async function loadReview() {
  const view = ui.view;
  try {
    const r = await call("GET", `/view/${encodeURIComponent(view)}/review`);
    if (view !== ui.view) return;
    const mask = await inflate(r.mask);
    r.fused = await inflate(r.fused);
    ui.reviewData = r;
    const { width: w, height: h } = ui.state;
    ui.layers.review = layerCanvas(w, h, (d) => {
      for (let i = 0; i < w * h; i++) if (mask[i]) { d[4 * i] = 255; d[4 * i + 1] = 30; d[4 * i + 2] = 30; d[4 * i + 3] = 255; }
    });
    $("review-info").textContent = `${view}: ${(100 * r.share).toFixed(1)}% of ${r.compared} px disagree with ${r.source}`;
    if (ui.showFused) buildLayers();
  } catch (e) {
    status(e.message, true);
  }
  draw();
}

function toggleReview() {
  ui.review = !ui.review;
  $("review").classList.toggle("on", ui.review);
  $("review-info").textContent = ui.review ? "loading…" : "";
  if (!ui.review) { ui.showFused = false; ui.layers.review = null; buildLayers(); draw(); return; }
  loadReview();
}
