// hcdata annotate: browser side. Plain JS, no build step. The server owns all state
// (prompts, undo history, label maps); every action is one POST that returns the view's state.
"use strict";

const KEYS = "1234567890qwertyuiopasdfghjk"; // class shortcuts, in class-id order (28)
const $ = (id) => document.getElementById(id);

const ui = {
  session: null, api: "", view: null, state: null,
  cls: Number(localStorage.getItem("hc.class") ?? 21), // sticky current class
  object: 0, tool: "point", images: {}, labels: null, overlay: null,
  stroke: null, busy: false,
};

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

async function act(method, path, body) {
  // One server action; shows errors instead of throwing them away.
  try {
    ui.busy = true;
    const t0 = performance.now();
    const st = await call(method, path, body);
    if (st.labels !== undefined) await setState(st);
    status(`saved · ${Math.round(performance.now() - t0)} ms`);
    return st;
  } catch (e) {
    status(e.message, true);
    return null;
  } finally {
    ui.busy = false;
  }
}

// ------------------------------------------------------------------ setup
async function init() {
  try {
    const { scans } = await call("GET", "/api/scans"); // this server annotates one scan
    ui.api = `/api/scan/${scans[0]}`;
    start(await call("GET", "/session"));
  } catch (e) {
    status(`cannot load the session: ${e.message}`, true);
  }
}

function start(info) {
  ui.session = info;
  $("scan").textContent = `scan ${info.scan_id}`;
  const eng = $("engine");
  eng.textContent = `engine: ${info.engine.name}`;
  if (info.engine.family === "classical") eng.classList.add("classical");
  buildPalette();
  buildStrip();
  bindEvents();
  setClass(ui.cls);
  pollProgress();
  showView(info.views[0].name);
}

function buildPalette() {
  const ol = $("palette");
  for (const c of ui.session.classes) {
    const li = document.createElement("li");
    li.dataset.cls = c.id;
    li.innerHTML = `<i style="background:rgb(${c.color})"></i><span>${c.name}</span><kbd>${KEYS[c.id]}</kbd>`;
    li.onclick = () => setClass(c.id);
    ol.appendChild(li);
  }
}

function buildStrip() {
  const strip = $("strip");
  for (const v of ui.session.views) {
    const d = document.createElement("div");
    d.className = "thumb" + (v.done ? " done" : "");
    d.dataset.view = v.name;
    d.innerHTML = `<img alt="${v.name}" src="${ui.api}/view/${v.name}/image.png"><span>${v.name}</span>`;
    d.onclick = () => showView(v.name);
    strip.appendChild(d);
  }
}

async function pollProgress() {
  try {
    const info = await call("GET", "/session");
    const p = info.progress;
    $("progress").textContent = p.error ? `encoder error: ${p.error}` :
      (p.encoded < p.total ? `encoding ${p.encoded}/${p.total}` : `encoded ${p.total}/${p.total}`);
    if (p.encoded < p.total && !p.error) setTimeout(pollProgress, 700);
  } catch (e) {
    setTimeout(pollProgress, 2000);
  }
}

// ------------------------------------------------------------------ views and drawing
async function showView(name) {
  ui.view = name;
  for (const t of document.querySelectorAll("#strip .thumb")) t.classList.toggle("on", t.dataset.view === name);
  if (!ui.images[name]) {
    const img = new Image();
    img.src = `${ui.api}/view/${name}/image.png`;
    await img.decode();
    ui.images[name] = img;
  }
  const st = await act("GET", `/view/${name}/state`);
  if (st) status(`${name}`);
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
  if (st.view !== ui.view) return;
  const lab = await inflate(st.labels);
  if (st.view !== ui.view) return;
  ui.state = st;
  const c = $("canvas");
  if (c.width !== st.width || c.height !== st.height) { c.width = st.width; c.height = st.height; }
  ui.labels = lab;
  buildOverlay();
  for (const t of document.querySelectorAll("#strip .thumb")) {
    const v = st.views[t.dataset.view];
    if (v) t.classList.toggle("done", v.done);
  }
  $("done").textContent = st.done ? "Mark not done" : "Mark done";
  $("done").classList.toggle("on", st.done);
  listPoints();
  draw();
}

function buildOverlay() {
  const { width: w, height: h } = ui.state;
  const img = new ImageData(w, h);
  const pal = ui.session.classes.map((c) => c.color);
  const lab = ui.labels, d = img.data;
  for (let i = 0; i < w * h; i++) {
    const k = lab[i];
    if (k === 255 || k === 0) continue; // unlabelled and background stay clear
    const col = pal[k];
    d[4 * i] = col[0]; d[4 * i + 1] = col[1]; d[4 * i + 2] = col[2]; d[4 * i + 3] = 255;
  }
  const oc = document.createElement("canvas");
  oc.width = w; oc.height = h;
  oc.getContext("2d").putImageData(img, 0, 0);
  ui.overlay = oc;
}

function draw() {
  const c = $("canvas"), g = c.getContext("2d");
  g.imageSmoothingEnabled = false;
  g.clearRect(0, 0, c.width, c.height);
  const img = ui.images[ui.view];
  if (img) g.drawImage(img, 0, 0, c.width, c.height);
  if (ui.overlay) {
    g.globalAlpha = $("opacity").value / 100;
    g.drawImage(ui.overlay, 0, 0);
    g.globalAlpha = 1;
  }
  const r = Math.max(2, c.width / 150);
  for (const p of ui.state ? ui.state.points : []) {
    g.beginPath();
    g.arc(p.x, p.y, r, 0, 2 * Math.PI);
    g.fillStyle = p.positive ? "#2f2" : "#f33";
    g.strokeStyle = "#000";
    g.lineWidth = r / 2;
    if (p.from) { g.strokeStyle = p.positive ? "#2f2" : "#f33"; g.stroke(); } // hollow: propagated
    else { g.fill(); g.stroke(); }
  }
  if (ui.stroke) {
    g.strokeStyle = ui.tool === "eraser" ? "rgba(255,255,255,.6)" : `rgba(${ui.session.classes[ui.cls].color},.8)`;
    g.lineWidth = 2 * ui.stroke.radius;
    g.lineCap = g.lineJoin = "round";
    g.beginPath();
    ui.stroke.points.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    if (ui.stroke.points.length === 1) g.lineTo(ui.stroke.points[0][0] + 0.01, ui.stroke.points[0][1]);
    g.stroke();
  }
}

function listPoints() {
  const ul = $("points");
  ul.innerHTML = "";
  const names = ui.session.classes.map((c) => c.name);
  for (const p of ui.state.points) {
    const li = document.createElement("li");
    li.className = p.from ? "prop" : "";
    li.dataset.id = p.id;
    li.innerHTML = `<span>${p.positive ? "+" : "−"} ${names[p.class]}${p.object ? " #" + p.object : ""}` +
      ` (${p.x.toFixed(0)}, ${p.y.toFixed(0)})${p.from ? " from " + p.from.view : ""}</span>`;
    const b = document.createElement("button");
    b.textContent = "×";
    b.title = p.from ? "drop this propagated point" : "delete this point (and its propagated copies)";
    b.onclick = () => act("POST", `/view/${ui.view}/delete`, { id: p.id });
    li.appendChild(b);
    ul.appendChild(li);
  }
  const objs = ui.state.objects.map((o) => `${names[o.class]}: mask ${o.choice + 1}/${o.n}`);
  $("current").textContent = `class: ${names[ui.cls]}${ui.object ? " (object " + ui.object + ")" : ""}` +
    (objs.length ? ` · ${objs.join(" · ")}` : "");
}

// ------------------------------------------------------------------ interaction
function setClass(k) {
  ui.cls = k;
  ui.object = 0;
  localStorage.setItem("hc.class", String(k));
  for (const li of document.querySelectorAll("#palette li")) li.classList.toggle("on", Number(li.dataset.cls) === k);
  if (ui.state) listPoints();
}

function setTool(t) {
  ui.tool = t;
  for (const n of ["point", "brush", "eraser"]) $("tool-" + n).classList.toggle("on", n === t);
}

function imagePoint(e) {
  const c = $("canvas"), r = c.getBoundingClientRect();
  const x = ((e.clientX - r.left) / r.width) * c.width;
  const y = ((e.clientY - r.top) / r.height) * c.height;
  return [Math.min(Math.max(x, 0), c.width - 0.001), Math.min(Math.max(y, 0), c.height - 0.001)];
}

function nearestPoint(x, y) {
  let best = null, bd = (Math.max(4, $("canvas").width / 60)) ** 2;
  for (const p of ui.state.points) {
    const d = (p.x - x) ** 2 + (p.y - y) ** 2;
    if (d < bd) { bd = d; best = p; }
  }
  return best;
}

function onDown(e) {
  if (!ui.state || ui.busy) return;
  e.preventDefault();
  const [x, y] = imagePoint(e);
  if (ui.tool === "point") {
    if (e.shiftKey) {
      const p = nearestPoint(x, y);
      if (p) act("POST", `/view/${ui.view}/delete`, { id: p.id });
      return;
    }
    // Send the clicked pixel's centre: the project's pixel convention, reproducible in replays.
    act("POST", `/view/${ui.view}/click`, {
      x: Math.floor(x) + 0.5, y: Math.floor(y) + 0.5, positive: e.button === 0,
      class: ui.cls, object: ui.object, propagate: $("propagate").checked,
    });
  } else {
    ui.stroke = { radius: Number($("brush").value), points: [[x, y]] };
    draw();
  }
}

function onMove(e) {
  if (!ui.stroke) return;
  ui.stroke.points.push(imagePoint(e));
  draw();
}

function onUp() {
  if (!ui.stroke) return;
  const s = ui.stroke;
  ui.stroke = null;
  act("POST", `/view/${ui.view}/stroke`, {
    class: ui.tool === "eraser" ? null : ui.cls, radius: s.radius, points: s.points,
  });
}

function cycle() {
  act("POST", `/view/${ui.view}/cycle`, { class: ui.cls, object: ui.object });
}

function history(kind) {
  act("POST", `/${kind}`, { view: ui.view });
}

function step(d) {
  const names = ui.session.views.map((v) => v.name);
  showView(names[(names.indexOf(ui.view) + d + names.length) % names.length]);
}

async function save() {
  const r = await act("POST", "/save", { all: true });
  if (r) status(`saved ${r.written.length} label maps`);
}

function bindEvents() {
  const c = $("canvas");
  c.addEventListener("mousedown", onDown);
  c.addEventListener("contextmenu", (e) => e.preventDefault());
  window.addEventListener("mousemove", onMove);
  window.addEventListener("mouseup", onUp);
  $("opacity").oninput = draw;
  $("tool-point").onclick = () => setTool("point");
  $("tool-brush").onclick = () => setTool("brush");
  $("tool-eraser").onclick = () => setTool("eraser");
  $("undo").onclick = () => history("undo");
  $("redo").onclick = () => history("redo");
  $("cycle").onclick = cycle;
  $("newobj").onclick = () => { ui.object += 1; listPoints(); };
  $("done").onclick = () => act("POST", `/view/${ui.view}/done`, { done: !ui.state.done });
  $("prior").onclick = () => act("POST", `/view/${ui.view}/prior`, {});
  $("save").onclick = save;
  window.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" && e.target.type === "number") return;
    const k = e.key.toLowerCase();
    if (e.ctrlKey || e.metaKey) {
      if (k === "z" && !e.shiftKey) history("undo");
      else if (k === "y" || (k === "z" && e.shiftKey)) history("redo");
      else if (k === "s") save();
      else return;
      e.preventDefault();
      return;
    }
    if (KEYS.includes(k) && k.length === 1) setClass(KEYS.indexOf(k));
    else if (k === "m") cycle();
    else if (k === "n") { ui.object += 1; listPoints(); }
    else if (k === "b") setTool("brush");
    else if (k === "x") setTool("eraser");
    else if (k === "v") setTool("point");
    else if (k === "[") $("brush").value = Math.max(1, Number($("brush").value) - 1);
    else if (k === "]") $("brush").value = Number($("brush").value) + 1;
    else if (k === "enter") $("done").click();
    else if (k === "arrowleft") step(-1);
    else if (k === "arrowright") step(1);
    else return;
    e.preventDefault();
  });
}

init();
