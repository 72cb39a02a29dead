// blepos live map: plain JavaScript, no build step. Draws the site (api/site) in an SVG whose
// user units are metres (y up), and follows poses, health and the model over Server-Sent
// Events (api/stream). The state it draws is kept in window.bleposDashboard (read by tests).
"use strict";

const SVG_NS = "http://www.w3.org/2000/svg";
const STALE_S = 10;  // a target without a pose for this long is drawn faded
const ERROR_WINDOW_S = 120;  // data time shown in the error plot
const PLOT_LABEL_PX = 11;  // the error plot's top margin holds its axis label (10 px text)

const S = (window.bleposDashboard = {
  site: null, targets: {}, health: null, model: null, events: 0, connected: false, streamErrors: 0, lastRender: 0, floor: null,
});

function el(name, attrs, parent) {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function label(text, x, y, parent) {
  // the world group flips y; flip text back so it reads upright
  const t = el("text", { class: "label", transform: `translate(${x},${y}) scale(1,-1)` }, parent);
  t.textContent = text;
  return t;
}

function colour(id) {
  let h = 0;
  for (const c of id) h = (h * 31 + c.charCodeAt(0)) >>> 0;
  return `hsl(${h % 360}, 70%, 42%)`;
}

function anchorXY(id) {
  const a = S.site && S.site.anchors.find((x) => x.id === id);
  return a ? [a.x_m, a.y_m] : null;
}

function floorOfZ(z) {
  // the floor holding a height (as blepos.wire.site.Site.floor_index): the last one starting at or below it
  const fl = S.site.floors || [];
  let k = 0;
  for (let i = 1; i < fl.length; i++) if (z >= fl[i].z_min_m) k = i;
  return fl.length ? fl[k].id : null;
}

function showFloor(id) {
  // a site with floors shows one floor plan at a time: its rooms, walls and anchors; the rest is hidden
  // (rooms, walls) or faded (anchors, targets)
  S.floor = id;
  for (const e of document.querySelectorAll("[data-floor]")) e.classList.toggle("other-floor", e.dataset.floor !== id);
}

function floorPicker(site) {
  const pick = document.getElementById("floor");
  pick.replaceChildren();
  const floors = site.floors || [];
  pick.hidden = floors.length < 2;
  for (const f of floors) {
    const o = document.createElement("option");
    o.value = f.id;
    o.textContent = f.name || f.id;
    pick.appendChild(o);
  }
  pick.onchange = () => showFloor(pick.value);
}

function drawSite(site) {
  S.site = site;
  floorPicker(site);
  document.getElementById("site-name").textContent = `${site.name || site.site_id} (${site.mode} mode)`;
  const b = site.bounds;
  const pad = 0.05 * Math.max(b.xmax_m - b.xmin_m, b.ymax_m - b.ymin_m) + 0.5;
  // world y is flipped: the visible box spans y in [-ymax, -ymin]
  document.getElementById("map").setAttribute("viewBox",
    [b.xmin_m - pad, -b.ymax_m - pad, b.xmax_m - b.xmin_m + 2 * pad, b.ymax_m - b.ymin_m + 2 * pad].join(" "));
  const gb = document.getElementById("layer-bounds");
  gb.replaceChildren();
  el("rect", { class: "bounds", x: b.xmin_m, y: b.ymin_m, width: b.xmax_m - b.xmin_m, height: b.ymax_m - b.ymin_m }, gb);
  const gr = document.getElementById("layer-rooms");
  gr.replaceChildren();
  for (const r of site.rooms || []) {
    const poly = el("polygon", { class: "room", points: r.points.map((p) => p.join(",")).join(" ") }, gr);
    if (r.floor) poly.dataset.floor = r.floor;
    el("title", {}, poly).textContent = r.name;
    const cx = r.points.reduce((s, p) => s + p[0], 0) / r.points.length;
    const cy = r.points.reduce((s, p) => s + p[1], 0) / r.points.length;
    const t = label(r.name, cx, cy, gr);
    t.classList.add("room-label");
    if (r.floor) t.dataset.floor = r.floor;
  }
  const gw = document.getElementById("layer-walls");
  gw.replaceChildren();
  for (const w of site.walls) {
    const line = el("line", { class: "wall", x1: w.x1_m, y1: w.y1_m, x2: w.x2_m, y2: w.y2_m }, gw);
    if (w.floor) line.dataset.floor = w.floor;
    el("title", {}, line).textContent = `${w.kind || "wall"}: ${w.attenuation_db} dB`;
  }
  const ga = document.getElementById("layer-anchors");
  ga.replaceChildren();
  for (const a of site.anchors) {
    const g = el("g", { class: "anchor", "data-anchor": a.id }, ga);
    const f = floorOfZ(a.z_m);
    if (f) g.dataset.floor = f;
    el("circle", { class: "ring", cx: a.x_m, cy: a.y_m, r: 0.3 }, g);
    el("circle", { class: "core", cx: a.x_m, cy: a.y_m, r: 0.12 }, g);
    el("title", {}, g).textContent = `${a.id} (${a.role}) at ${a.x_m}, ${a.y_m}, ${a.z_m} m`;
    label(a.id, a.x_m + 0.18, a.y_m + 0.18, g);
  }
  if ((site.floors || []).length > 1) showFloor(site.floors[0].id);
}

function targetGroup(id) {
  const layer = document.getElementById("layer-targets");
  let g = layer.querySelector(`g.target[data-target="${CSS.escape(id)}"]`);
  if (!g) {
    const c = colour(id);
    g = el("g", { class: "target", "data-target": id }, layer);
    el("polyline", { class: "truth-trail" }, g);
    const tm = el("g", { class: "truth", visibility: "hidden" }, g);
    el("line", { x1: -0.2, y1: -0.2, x2: 0.2, y2: 0.2 }, tm);
    el("line", { x1: -0.2, y1: 0.2, x2: 0.2, y2: -0.2 }, tm);
    el("title", {}, tm).textContent = `${id}: truth`;
    el("polyline", { class: "trail", stroke: c }, g);
    el("ellipse", { class: "ellipse", fill: c, stroke: c }, g);
    el("circle", { class: "marker", r: 0.15, fill: c }, g);
    label(id, 0, 0, g).classList.add("target-label");
  }
  return g;
}

function render() {
  const now = Date.now() / 1000;
  const links = document.getElementById("layer-links");
  links.replaceChildren();
  const nlosAnchors = new Set();
  for (const [id, t] of Object.entries(S.targets)) {
    const g = targetGroup(id);
    const age = t.age_s + (now - t.seen_s);
    g.classList.toggle("stale", age > STALE_S);
    if (t.floor) g.dataset.floor = t.floor;
    g.classList.toggle("other-floor", Boolean(S.floor && t.floor && t.floor !== S.floor));
    g.querySelector(".trail").setAttribute("points", t.trail.map((p) => p.join(",")).join(" "));
    const e = t.ellipse;
    const ell = g.querySelector(".ellipse");
    ell.setAttribute("rx", e.a_m);
    ell.setAttribute("ry", e.b_m);
    ell.setAttribute("transform", `translate(${t.x_m},${t.y_m}) rotate(${(e.angle_rad * 180) / Math.PI})`);
    const m = g.querySelector(".marker");
    m.setAttribute("cx", t.x_m);
    m.setAttribute("cy", t.y_m);
    m.setAttribute("data-x-m", String(t.x_m));
    m.setAttribute("data-y-m", String(t.y_m));
    m.setAttribute("data-t-s", String(t.t_s));
    g.setAttribute("data-nlos", t.anchors_nlos.join(","));
    const tm = g.querySelector(".truth");
    if (t.truth) {
      tm.setAttribute("visibility", "visible");
      tm.setAttribute("transform", `translate(${t.truth.x_m},${t.truth.y_m})`);
      tm.dataset.xM = String(t.truth.x_m);
      tm.dataset.yM = String(t.truth.y_m);
      g.querySelector(".truth-trail").setAttribute("points", (t.truth_trail || []).map((p) => p.join(",")).join(" "));
    } else {
      tm.setAttribute("visibility", "hidden");
    }
    g.querySelector(".target-label").setAttribute("transform", `translate(${t.x_m + 0.2},${t.y_m - 0.45}) scale(1,-1)`);
    if (age <= STALE_S) {
      const nlos = new Set(t.anchors_nlos);
      for (const a of t.anchors_used) {
        const xy = anchorXY(a);
        if (!xy) continue;
        el("line", { class: `link ${nlos.has(a) ? "nlos" : "los"}`, x1: t.x_m, y1: t.y_m, x2: xy[0], y2: xy[1] }, links);
      }
      for (const a of t.anchors_nlos) nlosAnchors.add(a);
    }
  }
  const beacons = (S.health && S.health.beacons) || {};
  for (const g of document.querySelectorAll("#layer-anchors g.anchor")) {
    g.classList.toggle("nlos", nlosAnchors.has(g.dataset.anchor));
    // beacon health from the localizer (health/{anchor}): ok, degraded, drifting, silent, unknown
    const b = beacons[g.dataset.anchor];
    const status = b ? b.status : "none";
    if (g.dataset.health !== status) {
      g.dataset.health = status;
      for (const c of [...g.classList]) if (c.startsWith("health-")) g.classList.remove(c);
      g.classList.add(`health-${status}`);
      let t = g.querySelector("title");
      if (!t) t = el("title", {}, g);
      t.textContent = b ? `${g.dataset.anchor}: ${b.status}${b.reasons.length ? " (" + b.reasons.join("; ") + ")" : ""}`
        : g.dataset.anchor;
    }
  }
  renderTables(now);
  renderErrors();
  showConnection();
  S.lastRender = now;
}

function renderErrors() {
  // the error against the truth over time, for the first target (by id) that has one: a small plot
  // of the last ERROR_WINDOW_S seconds of data time with the current error and the RMSE over them
  const box = document.getElementById("errors-pane");
  const id = Object.keys(S.targets).sort().find((k) => (S.targets[k].errors || []).length > 0);
  box.hidden = id === undefined;
  if (id === undefined) return;
  const errs = S.targets[id].errors;
  const tEnd = errs[errs.length - 1][0];
  const pts = errs.filter((e) => e[0] >= tEnd - ERROR_WINDOW_S);
  const eMax = Math.max(1, ...pts.map((e) => e[1]));
  // drawn in the element's own pixels (no stretched text), the axis label in a margin above the plot area
  const svg = document.getElementById("error-plot");
  const W = Math.max(svg.clientWidth, 100), H = Math.max(svg.clientHeight, 60);
  const top = PLOT_LABEL_PX + 4, bottom = H - 2, h = bottom - top;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.replaceChildren();
  el("rect", { class: "plot-frame", x: 0.5, y: 0.5, width: W - 1, height: H - 1 }, svg);
  el("line", { class: "plot-grid", x1: 0, y1: top, x2: W, y2: top }, svg);
  el("polyline", {
    class: "error-line",
    points: pts.map((e) => [(W * (e[0] - tEnd + ERROR_WINDOW_S)) / ERROR_WINDOW_S, bottom - (h * e[1]) / eMax].join(",")).join(" "),
  }, svg);
  const ax = el("text", { class: "plot-label", x: 4, y: PLOT_LABEL_PX + 1 }, svg);
  ax.textContent = `${eMax.toFixed(1)} m`;
  const rmse = Math.sqrt(pts.reduce((s, e) => s + e[1] * e[1], 0) / pts.length);
  const cap = document.getElementById("error-caption");
  cap.textContent = `${id}: error now ${errs[errs.length - 1][1].toFixed(2)} m; RMSE ${rmse.toFixed(2)} m over the ` +
    `last ${Math.min(ERROR_WINDOW_S, tEnd - pts[0][0]).toFixed(0)} s (${pts.length} poses)`;
  svg.dataset.points = String(pts.length);
  svg.dataset.rmse = rmse.toFixed(4);
}

function cell(tr, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  tr.appendChild(td);
}

function placeholder(tbody, text, columns) {
  const tr = document.createElement("tr");
  tr.className = "placeholder";
  const td = document.createElement("td");
  td.colSpan = columns;
  td.textContent = text;
  tr.appendChild(td);
  tbody.appendChild(tr);
}

function classifierText(t) {
  // what weighed this pose's readings: "unclassified" alone would read as "no classifier loaded"
  if (t.uses_classifier === false) return "not in this filter";
  if (t.classifier_version === "unclassified") return t.uses_classifier ? "fallback: no p(LOS) in time" : "none";
  return t.classifier_version;
}

function renderTables(now) {
  const tb = document.querySelector("#targets tbody");
  tb.replaceChildren();
  if (Object.keys(S.targets).length === 0) placeholder(tb, "waiting for poses", 8);
  for (const id of Object.keys(S.targets).sort()) {
    const t = S.targets[id];
    const tr = document.createElement("tr");
    tr.dataset.target = id;
    cell(tr, id);
    cell(tr, `${t.x_m.toFixed(2)}, ${t.y_m.toFixed(2)}`);
    cell(tr, [t.room, t.floor].filter(Boolean).join(", ") || "-", "where");
    cell(tr, t.ellipse.a_m.toFixed(2));
    cell(tr, t.n_eff.toFixed(0));
    cell(tr, t.anchors_nlos.join(", ") || "-", "nlos");
    cell(tr, classifierText(t), "classifier");
    cell(tr, `${(t.age_s + (now - t.seen_s)).toFixed(1)} s`);
    tb.appendChild(tr);
  }
  const h = S.health;
  if (!h) return;  // the page's "waiting for the services" row stays
  const sb = document.querySelector("#services tbody");
  sb.replaceChildren();
  for (const s of h.services) {
    const tr = document.createElement("tr");
    tr.dataset.service = s.service;
    tr.className = s.alive ? "up" : "down";
    cell(tr, s.service);
    cell(tr, s.alive ? "alive" : "down", "state");
    cell(tr, String(s.instances.length));
    cell(tr, s.errors ? `${s.errors.count_rejected_total} (last: ${s.errors.last_reason})` : "0");
    sb.appendChild(tr);
  }
  const sc = Object.values(h.selfcal || {});
  const scEl = document.getElementById("selfcal");
  scEl.hidden = sc.length === 0;
  scEl.textContent = sc.map((e) =>
    `self-calibration (${e.instance_id}): reference power ${e.offset_db >= 0 ? "+" : ""}${e.offset_db.toFixed(1)} ` +
    `dB from the site file's (sd ${e.offset_sd_db.toFixed(1)}), exponent ${e.gamma.toFixed(2)}, ` +
    `${e.epochs} epochs`).join("; ");
  document.getElementById("counts").textContent =
    `${h.targets} target(s); poses received ${h.counts.poses}; events ${S.events}` +
    (h.bus_connected ? "" : "; bus: no router");
}

function onPoses(data) {
  const seen = Date.now() / 1000;
  for (const t of data.targets) S.targets[t.target_id] = Object.assign(t, { seen_s: seen });
  for (const id of data.removed) {
    delete S.targets[id];
    const g = document.querySelector(`#layer-targets g.target[data-target="${CSS.escape(id)}"]`);
    if (g) g.remove();
  }
}

function onModel(m) {
  S.model = m;
  const span = document.getElementById("model");
  if (m && m.model_version) {
    span.textContent = `model ${m.model_version}: p_los ${m.p_los.toFixed(2)}` +
      (m.auc != null ? `, AUC ${m.auc.toFixed(3)}` : "") + `, ${m.n_train} training points`;
    span.className = "status ok";
    span.title = span.textContent;  // in full: a narrow header cuts the badge
  }
}

function setConnected(ok) {
  S.connected = ok;
  showConnection();
}

function showConnection() {
  // "waiting for poses" until the first one (the site is drawn already), then "live"
  const c = document.getElementById("conn");
  const text = !S.connected && S.streamErrors > 0 ? "reconnecting" : Object.keys(S.targets).length ? "live" : "waiting for poses";
  if (c.textContent !== text) c.textContent = text;
  c.className = `status${text === "live" ? " ok" : text === "reconnecting" ? " bad" : ""}`;
}

function connect() {
  const es = new EventSource("api/stream");
  es.onopen = () => setConnected(true);
  es.onerror = () => {  // EventSource retries by itself
    S.streamErrors += 1;
    setConnected(false);
  };
  const handle = (fn) => (ev) => {
    S.events += 1;
    fn(JSON.parse(ev.data));
  };
  es.addEventListener("poses", handle(onPoses));
  es.addEventListener("health", handle((h) => { S.health = h; }));
  es.addEventListener("model", handle(onModel));
  S.source = es;
}

async function loadSite() {
  // the page carries the site inline (drawn before anything else arrives); api/site when it does not
  const inline = document.getElementById("site-data");
  if (inline && inline.textContent.trim().startsWith("{")) return JSON.parse(inline.textContent);
  const r = await fetch("api/site");
  if (!r.ok) throw new Error(`api/site: HTTP ${r.status}`);
  return r.json();
}

async function start() {
  drawSite(await loadSite());
  render();
  connect();
  // redraw at most ~10 times a second, whatever the event rate
  const loop = () => {
    if (S.site) render();
    setTimeout(() => requestAnimationFrame(loop), 100);
  };
  loop();
}

start().catch((err) => {
  console.error("blepos dashboard:", err);
  document.getElementById("conn").textContent = `error: ${err.message}`;
});
