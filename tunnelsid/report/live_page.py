"""The live campaign page (HTML and its script), served by ``tunnelsid.campaign.watch``.

The page draws everything from the JSON snapshots the server pushes on ``/events``
(Server-Sent Events; the browser's EventSource reconnects by itself, so the page survives a
campaign that is stopped and resumed on the same port). Figures are plotly (``/plotly.min.js``
is the plotly package's own bundle: no network), updated in place with ``Plotly.react``.
All text from the snapshot is set with ``textContent``, never parsed as HTML. The last
snapshot is kept in ``window.tunnelsidState`` (what the browser tests compare with the journal).
"""

from __future__ import annotations

_STYLE = """
body{font-family:system-ui,sans-serif;margin:1em 2em;color:#222}
h1{font-size:1.4em;margin:.2em 0} h2{font-size:1.15em;margin:1.2em 0 .3em}
#status{font-size:.9em;color:#555} #status.down{color:#b00}
#bar{height:10px;background:#eee;border-radius:5px;overflow:hidden;margin:.4em 0;max-width:40em}
#bar>div{height:100%;background:#1f77b4;width:0}
table{border-collapse:collapse;font-size:.9em} td,th{border:1px solid #ccc;padding:2px 8px}
.fig{width:100%;max-width:60em;height:320px} .suspect{color:#b00;font-weight:bold}
.grid{display:flex;flex-wrap:wrap;gap:1em} .card{flex:1 1 28em}
.mono{font-family:ui-monospace,monospace;font-size:.85em}
"""

_SCRIPT = r"""
"use strict";
function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  if (cls) e.className = cls;
  return e;
}
function fmt(x, d) {
  if (x === null || x === undefined || Number.isNaN(x)) return "-";
  if (typeof x !== "number") return String(x);
  return Math.abs(x) >= 1e4 || (Math.abs(x) < 1e-3 && x !== 0) ? x.toExponential(d || 3)
    : x.toPrecision(d || 4);
}
function section(id, title) {
  let s = document.getElementById(id);
  if (!s) {
    s = el("section"); s.id = id;
    s.appendChild(el("h2", title));
    document.getElementById("sections").appendChild(s);
  }
  return s;
}
let created = false;  // a new card changes the others' widths: plots are resized after
function child(parent, id, tag, cls) {
  let c = document.getElementById(id);
  if (!c) { c = el(tag || "div", null, cls); c.id = id; parent.appendChild(c); created = true; }
  return c;
}
const LAYOUT = {margin: {l: 60, r: 20, t: 30, b: 45}, template: "plotly_white",
                legend: {orientation: "h"}};
function plot(div, traces, layout) {
  Plotly.react(div, traces, Object.assign({}, LAYOUT, layout), {responsive: true,
    displaylogo: false});
}

function renderHeader(s) {
  document.getElementById("title").textContent =
    "Campaign " + (s.campaign || "") + " (live)";
  const p = s.progress || {done: 0, planned: 0, text: "0 / 0 points"};
  document.getElementById("progress").textContent = p.text;
  document.getElementById("bar").firstChild.style.width =
    (p.planned ? 100 * p.done / p.planned : 0) + "%";
  const c = s.current;
  let text = "campaign finished: no step pending";
  if (c) {
    const where = Object.entries(c.setpoints).map(([k, v]) => k + "=" + fmt(v)).join(" ");
    text = (c.kind === "data" ? "point " + c.point : c.kind) + " (" + c.state + "): " + where;
  }
  document.getElementById("current").textContent = text;
}

function renderJournal(s) {
  const j = s.journal; const sec = section("journal", "Journal");
  const t = child(sec, "journal-steps", "table"); t.replaceChildren();
  const states = ["pending", "commanded", "settled", "acquired", "reduced", "skipped"];
  const head = el("tr"); head.appendChild(el("th", "kind"));
  states.forEach(x => head.appendChild(el("th", x))); t.appendChild(head);
  Object.entries(j.steps).forEach(([kind, counts]) => {
    const tr = el("tr"); tr.appendChild(el("td", kind));
    states.forEach(x => { const td = el("td", counts[x] || 0); td.dataset.state = x;
                          td.dataset.kind = kind; tr.appendChild(td); });
    t.appendChild(tr);
  });
  const summary = child(sec, "journal-summary", "p");
  summary.textContent = "done " + j.done + ", pending " + j.pending + ", faults " +
    j.faults.length + ", sessions " + j.sessions;
  const faults = child(sec, "journal-faults", "ul"); faults.replaceChildren();
  j.faults.concat(j.stops).forEach(e => faults.appendChild(
    el("li", e.kind + ": " + e.message, e.kind === "stop" ? "" : "suspect")));
}

function renderResponses(s) {
  const sec = section("responses", "Live model and new points");
  const grid = child(sec, "responses-grid", "div", "grid");
  Object.entries(s.responses || {}).forEach(([r, info]) => {
    const card = child(grid, "card-" + r, "div", "card");
    const head = child(card, "model-" + r, "p", "mono");
    const m = info.model || {};
    if (m.error) head.textContent = r + ": " + m.error;
    else if (m.terms) {
      head.textContent = r + " = " + m.terms.join(" + ") + "   PSE " + fmt(m.pse) +
        "   rms " + fmt(m.rms_fit) + "   n " + m.n_points;
      head.dataset.pse = m.pse;
    } else head.textContent = r + ": no model yet";
    const conf = child(card, "confirm-" + r, "p");
    const cf = info.confirmation;
    conf.textContent = cf && cf.n ? "confirmation points: " + cf.n + ", rms error " +
      fmt(cf.rms) + " (the model claims " + fmt(cf.expected_rms) + "), inside 95 % PI " +
      fmt(100 * cf.coverage_95, 3) + " %, p " + fmt(cf.p_value, 2) : "";
    const sus = child(card, "suspect-" + r, "p");
    sus.textContent = info.n_suspect + " suspect point(s) (outside the 99 % prediction interval)";
    sus.className = info.n_suspect ? "suspect" : "";
    const pts = info.points.map((p, i) => Object.assign({n: i + 1}, p))
      .filter(p => p.residual !== null);
    const x = pts.map(p => p.n), y = pts.map(p => p.residual);
    plot(child(card, "fig-resid-" + r, "div", "fig"), [
      {x: x, y: y, mode: "markers", type: "scatter", name: "residual",
       error_y: {type: "data", symmetric: false, array: pts.map(p => p.upper - p.predicted),
                 arrayminus: pts.map(p => p.predicted - p.lower), color: "#aaa"},
       text: pts.map(p => "point " + p.point + (p.suspect ? " SUSPECT" : "")),
       marker: {color: pts.map(p => p.suspect ? "#d62728" : "#1f77b4"), size: 7}},
    ], {title: r + ": new point minus prediction (bars: 99 % PI)",
        xaxis: {title: "data point (arrival order)", range: [0, info.points.length + 1]},
        yaxis: {title: "residual"}});
  });
}

function renderChecks(s) {
  const sec = section("checks", "Check standards (control chart)");
  const grid = child(sec, "checks-grid", "div", "grid");
  Object.entries(s.check_standards || {}).forEach(([r, c]) => {
    const card = child(grid, "check-" + r, "div", "card");
    const text = child(card, "check-text-" + r, "p");
    if (!c.n) { text.textContent = r + ": no check-standard point yet"; return; }
    const d = c.drift;
    text.textContent = r + ": n " + c.n + ", mean " + fmt(c.mean) + ", 3-sigma limits [" +
      fmt(c.lcl) + ", " + fmt(c.ucl) + "]" + (d ? ", drift " + fmt(d.per_hour) + " /h (p " +
      fmt(d.p, 2) + (d.drifting ? ", DRIFTING" : "") + ")" : "");
    const idx = c.values.map((_, i) => i + 1);
    const line = (v, name, dash) => ({x: [1, Math.max(c.n, 2)], y: [v, v], mode: "lines",
      name: name, line: {dash: dash, color: dash ? "#d62728" : "#2ca02c"}});
    const traces = [{x: idx, y: c.values, mode: "lines+markers", name: r,
      marker: {color: c.values.map((_, i) => c.out.includes(i) ? "#d62728" : "#1f77b4")}},
      line(c.mean, "mean")];
    if (c.ucl !== null) traces.push(line(c.ucl, "+3 sigma", "dash"),
                                     line(c.lcl, "-3 sigma", "dash"));
    plot(child(card, "fig-check-" + r, "div", "fig"), traces,
         {title: r + " check standard", xaxis: {title: "check-standard point",
          range: [0.5, Math.max(c.n, 2) + 0.5]}});
  });
}

function renderVariance(s) {
  const v = s.variance; const sec = section("variance", "Prediction variance and augmentation");
  const text = child(sec, "variance-text", "p");
  if (!v || !v.points) { text.textContent = "no live model yet"; return; }
  const [fx, fy] = v.factors;
  const yOf = p => fy === undefined ? 0 : p[fy];
  text.textContent = v.response + ": 95 % confidence half-width of the mean prediction" +
    (v.max ? "; largest at " + Object.entries(v.max.where).map(([k, x]) => k + "=" +
    fmt(x)).join(" ") : "") + "; " + v.augment.length + " augmentation point(s) planned" +
    ((v.next_augment || []).length ? "; next round (if the design ended now): " +
      v.next_augment.map(p => "(" + Object.values(p).map(x => fmt(x, 3)).join(", ") + ")")
        .join(" ") : "");
  const traces = [{x: v.points[fx], y: fy === undefined ? v.points[fx].map(() => 0) :
      v.points[fy], mode: "markers", type: "scatter", name: "region",
      marker: {color: v.half_width, colorscale: "Viridis", showscale: true, size: 6,
               colorbar: {title: "half-width"}}}];
  if (v.max) traces.push({x: [v.max.where[fx]], y: [yOf(v.max.where)], mode: "markers",
    name: "largest variance", marker: {symbol: "star", size: 16, color: "#d62728"}});
  if (v.augment.length) traces.push({x: v.augment.map(p => p[fx]), y: v.augment.map(yOf),
    mode: "markers", name: "augmentation points",
    marker: {symbol: "x", size: 11, color: v.augment.map(p =>
      p.state === "reduced" ? "#555" : "#ff7f0e")}});
  const next = v.next_augment || [];
  if (next.length) traces.push({x: next.map(p => p[fx]), y: next.map(yOf), mode: "markers",
    name: "next augmentation (if the design ended now)",
    marker: {symbol: "diamond-open", size: 13, color: "#d62728", line: {width: 2}}});
  plot(child(sec, "fig-variance", "div", "fig"), traces,
       {xaxis: {title: fx}, yaxis: {title: fy || ""}, height: 380});
}

function renderRealtime(s) {
  const rt = s.realtime; if (!rt) return;
  const sec = section("realtime", "Dynamic runs: real-time frequency-domain estimates");
  const text = child(sec, "realtime-text", "p");
  text.textContent = rt.runs.length + " run estimate(s); after every cycle, bars 2 s.e.;" +
    " each parameter relative to its latest value";
  const grid = child(sec, "realtime-grid", "div", "grid");
  rt.runs.forEach((run, i) => {
    const est = run.estimates || [];
    if (!est.length) return;
    const last = est[est.length - 1];
    const names = Object.keys(last.parameters).filter(n => n !== "C0");
    const card = child(grid, "rt-card-" + i, "div", "card");
    const line = child(card, "rt-text-" + i, "p", "mono");
    line.textContent = "run " + run.run + " " + run.response + " (" + run.input + "): " +
      names.map(n => n + " " + fmt(last.parameters[n]) + " +- " +
                     fmt(last.std_errors[n], 2)).join(", ");
    const traces = names.map(n => {
      const ref = last.parameters[n] || 1;
      return {x: est.map(e => e.time), y: est.map(e => e.parameters[n] / ref), name: n,
        mode: "lines+markers",
        error_y: {type: "data", array: est.map(e => 2 * (e.std_errors[n] || 0) / Math.abs(ref))}};
    });
    plot(child(card, "fig-rt-" + i, "div", "fig"), traces,
         {title: "run " + run.run + " " + run.response, xaxis: {title: "time in run (s)"},
          yaxis: {title: "estimate / latest"}});
  });
}

function render(s) {
  window.tunnelsidState = s;
  const st = document.getElementById("status");
  if (s.status !== "running") { st.textContent = s.status + (s.error ? ": " + s.error : "");
                                return; }
  st.textContent = "live: updated " + new Date(s.time * 1000).toLocaleTimeString();
  st.className = "";
  if (s.journal) {
    renderHeader(s); renderJournal(s); renderResponses(s); renderChecks(s); renderVariance(s);
  } else {
    document.getElementById("progress").textContent = "dynamic runs: " +
      (s.realtime ? s.realtime.runs.length : 0) + " estimated";
  }
  renderRealtime(s);
  if (created) {
    document.querySelectorAll(".js-plotly-plot").forEach(d => Plotly.Plots.resize(d));
    created = false;
  }
  window.tunnelsidRendered = (window.tunnelsidRendered || 0) + 1;
}

const source = new EventSource("/events");
source.addEventListener("state", e => render(JSON.parse(e.data)));
source.onerror = () => {
  const st = document.getElementById("status");
  st.textContent = "campaign process not reachable: reconnecting (a resumed campaign on this" +
    " port continues here)";
  st.className = "down";
};
"""


def page_html() -> str:
    """The live page (static: every number arrives later through the event stream)."""
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        "<title>tunnelsid live campaign</title><link rel='icon' href='data:,'>"
        f"<style>{_STYLE}</style>"
        "<script src='/plotly.min.js'></script></head><body>"
        "<h1 id='title'>Campaign (live)</h1><p id='status'>connecting</p>"
        "<p><b id='progress'>-</b> &nbsp; <span id='current'></span></p>"
        "<div id='bar'><div></div></div><div id='sections'></div>"
        f"<script>{_SCRIPT}</script></body></html>"
    )
