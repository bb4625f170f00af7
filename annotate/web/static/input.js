// hcdata annotate: the annotator's input (mouse, wheel, keyboard, tools); loaded after app.js,
// whose state (ui) and drawing it drives. Starts the page.
"use strict";

// ------------------------------------------------------------------ interaction
function setClass(k) {
  ui.cls = k;
  ui.object = 0;
  localStorage.setItem("hc.class", String(k));
  for (const li of document.querySelectorAll("#palette li")) li.classList.toggle("on", Number(li.dataset.cls) === k);
  if (ui.state) listPoints();
}

function filterPalette() {
  const q = $("search").value.trim().toLowerCase();
  for (const li of document.querySelectorAll("#palette li")) {
    const name = ui.session.classes[Number(li.dataset.cls)].name.toLowerCase();
    li.hidden = q !== "" && !name.replaceAll("_", " ").includes(q) && !name.includes(q);
  }
}

function setTool(t) {
  ui.tool = t;
  for (const n of ["point", "box", "brush", "eraser"]) $("tool-" + n).classList.toggle("on", n === t);
}

function canvasPoint(e) {
  const c = $("canvas"), r = c.getBoundingClientRect();
  return [((e.clientX - r.left) / r.width) * c.width, ((e.clientY - r.top) / r.height) * c.height];
}

function imagePoint(e) {
  const [cx, cy] = canvasPoint(e), z = ui.zoom;
  const x = (cx - z.tx) / z.s, y = (cy - z.ty) / z.s;
  return [Math.min(Math.max(x, 0), ui.state.width - 0.001), Math.min(Math.max(y, 0), ui.state.height - 0.001)];
}

function inside(e) {
  const [cx, cy] = canvasPoint(e), z = ui.zoom;
  const x = (cx - z.tx) / z.s, y = (cy - z.ty) / z.s;
  return x >= 0 && y >= 0 && x < ui.state.width && y < ui.state.height;
}

function nearestPoint(x, y) {
  let best = null, bd = (8 / ui.zoom.s) ** 2;
  for (const p of ui.state.points) {
    const d = (p.x - x) ** 2 + (p.y - y) ** 2;
    if (d < bd) { bd = d; best = p; }
  }
  return best;
}

function onDown(e) {
  if (!ui.state) return;
  e.preventDefault();
  if (e.button === 1 || (e.button === 0 && ui.spaceDown)) { // pan: middle drag or Space + drag
    ui.pan = { x: e.clientX, y: e.clientY, tx: ui.zoom.tx, ty: ui.zoom.ty };
    return;
  }
  if (!inside(e)) return;
  const [x, y] = imagePoint(e);
  clearPreview();
  if (ui.tool === "point") {
    if (e.shiftKey) {
      const p = nearestPoint(x, y);
      if (p) act("POST", `/view/${ui.view}/delete`, { id: p.id });
      return;
    }
    // Send the clicked pixel's centre: the project's pixel convention, reproducible in replays.
    const body = {
      x: Math.floor(x) + 0.5, y: Math.floor(y) + 0.5, positive: e.button === 0,
      class: ui.cls, object: ui.object, propagate: $("propagate").checked, lift: $("lift").checked,
    };
    const pend = { ...body, pending: true, view: ui.view };
    ui.pending.push(pend);
    draw();
    if (ui.state && !ui.state.encoded && !(ui.ready && ui.ready.has(ui.view)))
      status(`${ui.view} is still encoding: the click lands when it is ready`);
    act("POST", `/view/${ui.view}/click`, body, (st) => {
      ui.pending = ui.pending.filter((p) => p !== pend);
      if (st && st.propagated) status(`saved · ${body.lift ? "mask lifted" : "point propagated"} to ${st.propagated.length} views`);
      showHint(st);
      draw();
    });
  } else if (ui.tool === "box") {
    ui.box = { x0: x, y0: y, x1: x, y1: y };
  } else {
    ui.stroke = { radius: Number($("brush").value), points: [[x, y]] };
    draw();
  }
}

function uncarry() {
  act("POST", `/view/${ui.view}/uncarry`, {}, (st) => {
    const u = st && st.uncarried;
    status(u ? `took back ${u.dropped} (carried from ${u.from}) in ${ui.view}` : `nothing carried into ${ui.view}`);
  });
}

function showHint(st) {
  // A click that changed under 1 % of the region it aimed at: say what else there is.
  const h = $("hint");
  const c = st && st.changed;
  if (!c || !c.little) { h.hidden = true; h.textContent = ""; return; }
  const pct = (100 * c.share).toFixed(c.share < 0.001 ? 2 : 1);
  h.textContent = `That click changed ${pct} % of the region (${c.pixels} px). ` +
    "Paint it with the brush (B), try the next mask (M), or draw a box (C).";
  h.hidden = false;
}

function onMove(e) {
  if (ui.pan) {
    const c = $("canvas"), r = c.getBoundingClientRect(), k = c.width / r.width;
    ui.zoom.tx = ui.pan.tx + (e.clientX - ui.pan.x) * k;
    ui.zoom.ty = ui.pan.ty + (e.clientY - ui.pan.y) * k;
    draw();
    return;
  }
  if (!ui.state) return;
  if (ui.box) { [ui.box.x1, ui.box.y1] = imagePoint(e); draw(); return; }
  if (ui.stroke) { ui.stroke.points.push(imagePoint(e)); draw(); return; }
  if (ui.tool === "point" && e.target === $("canvas") && $("hover").checked && inside(e)) schedulePreview(e);
}

function onUp() {
  if (ui.pan) { ui.pan = null; return; }
  if (ui.box) {
    const b = ui.box;
    ui.box = null;
    const box = [Math.min(b.x0, b.x1), Math.min(b.y0, b.y1), Math.max(b.x0, b.x1), Math.max(b.y0, b.y1)];
    if (box[2] - box[0] < 1 || box[3] - box[1] < 1) { draw(); return; }
    const pend = { box, pending: true, view: ui.view };
    ui.pending.push(pend);
    act("POST", `/view/${ui.view}/click`, { box, class: ui.cls, object: ui.object }, () => {
      ui.pending = ui.pending.filter((p) => p !== pend);
      draw();
    });
    draw();
    return;
  }
  if (!ui.stroke) return;
  const s = ui.stroke;
  ui.stroke = null;
  act("POST", `/view/${ui.view}/stroke`, {
    class: ui.tool === "eraser" ? null : ui.cls, radius: s.radius, points: s.points,
    lift: $("lift").checked,
  });
}

function clearPreview() {
  clearTimeout(ui.hoverTimer);
  ui.hoverSeq++;
  if (ui.layers.preview) { ui.layers.preview = null; draw(); }
}

function schedulePreview(e) {
  // Debounced: one request after the pointer rests, stale answers are dropped.
  clearPreview();
  const [x, y] = imagePoint(e);
  const seq = ui.hoverSeq, view = ui.view;
  ui.hoverTimer = setTimeout(async () => {
    if (ui.pending.length) return;
    try {
      const r = await call("POST", `/view/${view}/preview`, {
        x: Math.floor(x) + 0.5, y: Math.floor(y) + 0.5, positive: true, class: ui.cls, object: ui.object,
      });
      if (seq !== ui.hoverSeq || view !== ui.view || !r.mask) return;
      const m = await inflate(r.mask), col = ui.session.classes[ui.cls].color;
      const { width: w, height: h } = ui.state;
      ui.layers.preview = layerCanvas(w, h, (d) => {
        for (let i = 0; i < w * h; i++) if (m[i]) { d[4 * i] = col[0]; d[4 * i + 1] = col[1]; d[4 * i + 2] = col[2]; d[4 * i + 3] = 255; }
      });
      draw();
    } catch (err) { /* a preview is optional */ }
  }, PREVIEW_MS);
}

function cycle() {
  act("POST", `/view/${ui.view}/cycle`, { class: ui.cls, object: ui.object });
}

function history(kind) {
  act("POST", `/${kind}`, { view: ui.view }, (st) => {
    if (!st || !st.step) { status(`nothing to ${kind} in ${ui.view}`); return; }
    const others = st.touched.filter((v) => v !== ui.view);
    status(`${kind === "undo" ? "undid" : "redid"} ${st.step.what} in ${st.step.view}` +
      (others.length ? ` · also changed ${others.join(", ")}` : ""));
    for (const t of document.querySelectorAll("#strip .thumb")) {
      if (!st.touched.includes(t.dataset.view)) continue;
      t.classList.remove("flash");
      void t.offsetWidth; // restart the animation
      t.classList.add("flash");
    }
  });
}

function step(d) {
  const names = ui.session.views.map((v) => v.name);
  showView(names[(names.indexOf(ui.view) + d + names.length) % names.length]);
}

function nextUnlabelled(d = 1) {
  const regs = ui.state ? ui.state.unlabelled : [];
  if (!regs.length) { status("no unlabelled pixels in this view"); return; }
  ui.regionIndex = (ui.regionIndex + d + regs.length) % regs.length;
  const r = regs[ui.regionIndex];
  focusBox(r.x, r.y, r.w, r.h);
  status(`unlabelled region ${ui.regionIndex + 1}/${regs.length}: ${r.n} px`);
}

async function save() {
  const r = await act("POST", "/save", { all: true }, () => {});
  if (r) status(`saved ${r.written.length} label maps`);
}

function bindEvents() {
  const c = $("canvas");
  c.addEventListener("mousedown", onDown);
  c.addEventListener("contextmenu", (e) => e.preventDefault());
  c.addEventListener("mouseleave", clearPreview);
  c.addEventListener("wheel", (e) => {
    e.preventDefault();
    const [cx, cy] = canvasPoint(e);
    zoomAt(cx, cy, Math.exp(-e.deltaY * 0.0015));
  }, { passive: false });
  window.addEventListener("mousemove", onMove);
  window.addEventListener("mouseup", onUp);
  window.addEventListener("resize", fit);
  $("opacity").oninput = draw;
  $("tool-point").onclick = () => setTool("point");
  $("tool-box").onclick = () => setTool("box");
  $("tool-brush").onclick = () => setTool("brush");
  $("tool-eraser").onclick = () => setTool("eraser");
  $("undo").onclick = () => history("undo");
  $("uncarry").onclick = uncarry;
  $("redo").onclick = () => history("redo");
  $("cycle").onclick = cycle;
  $("newobj").onclick = () => { ui.object += 1; listPoints(); };
  $("done").onclick = () => act("POST", `/view/${ui.view}/done`, { done: !ui.state.done });
  $("prior").onclick = () => act("POST", `/view/${ui.view}/prior`, {});
  $("save").onclick = save;
  $("fit").onclick = fit;
  $("review").onclick = toggleReview;
  $("next-todo").onclick = nextUnlabelled;
  // Inputs give the keyboard back as soon as they are used: shortcuts stay live.
  $("brush").addEventListener("change", (e) => e.target.blur());
  for (const id of ["opacity", "propagate", "lift", "hover", "scans"]) $(id).addEventListener("change", (e) => e.target.blur());
  const search = $("search");
  search.addEventListener("input", filterPalette);
  search.addEventListener("keydown", (e) => {
    if (e.key === "Enter") {
      const li = [...document.querySelectorAll("#palette li")].find((n) => !n.hidden);
      if (li) setClass(Number(li.dataset.cls));
    }
    if (e.key === "Enter" || e.key === "Escape") {
      search.value = ""; filterPalette(); search.blur(); e.preventDefault();
    }
    e.stopPropagation();
  });
  window.addEventListener("keyup", (e) => { if (e.key === " ") ui.spaceDown = false; });
  window.addEventListener("keydown", (e) => {
    if (e.target === search) return;
    if (e.target.tagName === "INPUT" && e.target.type === "number" && /^[0-9]$|^Backspace$|^Delete$/.test(e.key)) return;
    if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") {
      e.target.blur(); // give the keyboard back; Enter / Esc only confirm the input
      if (e.key === "Enter" || e.key === "Escape") { e.preventDefault(); return; }
    }
    const k = e.key.toLowerCase();
    if (e.altKey && k === "z") { uncarry(); e.preventDefault(); return; }
    if (e.ctrlKey || e.metaKey) {
      if (k === "z" && !e.shiftKey) history("undo");
      else if (k === "y" || (k === "z" && e.shiftKey)) history("redo");
      else if (k === "s") save();
      else return;
      e.preventDefault();
      return;
    }
    if (k === " ") { ui.spaceDown = true; e.preventDefault(); return; }
    if (k === "/") { search.focus(); e.preventDefault(); return; }
    if (k === "tab") { nextUnlabelled(e.shiftKey ? -1 : 1); e.preventDefault(); return; }
    if (e.shiftKey && k === "f") { if (ui.review) { ui.showFused = !ui.showFused; buildLayers(); draw(); } e.preventDefault(); return; }
    if (KEYS.includes(k) && k.length === 1) setClass(KEYS.indexOf(k));
    else if (k === "m") cycle();
    else if (k === "n") { ui.object += 1; listPoints(); }
    else if (k === "b") setTool("brush");
    else if (k === "x") setTool("eraser");
    else if (k === "v") setTool("point");
    else if (k === "c") setTool("box");
    else if (k === "l") toggleReview();
    else if (k === "z") fit();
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
