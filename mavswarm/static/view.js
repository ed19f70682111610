// mavswarm live view and report: one renderer, two sources (a polling server, or data embedded in the page).
(function () {
  "use strict";
  var ERRORS_MS = 400, lastErrors = -Infinity;
  var MAXPTS = 6000, TRAIL_S = 20.0, POLL_MS = 100, LIVE_WINDOW_S = 90.0;
  var COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"];
  // a swarm: beyond the eight colours above, every vehicle its own hue (golden-angle steps: neighbours in the
  // order differ most); legends list followers, not axes, and give way to the markers' own labels when long
  var LEGEND_MAX = 12, LINK_BARS = 8;
  function color(v, n) {
    if (n <= COLORS.length) return COLORS[v % COLORS.length];
    return "hsl(" + ((v * 137.508) % 360).toFixed(1) + ", 70%, " + (v % 2 ? 38 : 50) + "%)";
  }
  function shortName(name, n) { var m = /(\d+)$/.exec(name); return n > LEGEND_MAX && m ? m[1] : name; }
  var eventsDrawn = -1;
  var GUARD = /hold|abort|lost|jump|stale|reboot|separation|geofence|interrupt/i;
  var S = { meta: null, seq: 0, seqCount: 0, t: [], phase: [], pos: [], err: [], minsep: [], events: [], links: {},
            tEngage: null, summary: null, live: true, separation: null, minSepSeen: null };
  var view = window.mavswarmView = { updates: 0, errors: 0, lastT: null, state: S, stamps: [] };

  function fmt(x, d) { return (x === null || x === undefined || !isFinite(x)) ? "n/a" : x.toFixed(d); }
  function ms(x) {
    if (x === null || x === undefined) return "n/a";
    return x < 1 ? (x * 1e3).toFixed(1) + " ms" : x.toFixed(2) + " s";
  }
  function el(id) { return document.getElementById(id); }

  function merge(d) {
    if (d.meta) S.meta = d.meta;
    var k = d.ticks;
    for (var i = 0; i < k.t.length; i++) {
      S.t.push(k.t[i]); S.phase.push(k.phase[i]); S.pos.push(k.pos[i]); S.err.push(k.err[i]);
      S.minsep.push(k.min_sep[i]);
      var sep = k.min_sep[i];  // live: the lowest separation among the records this page received
      if (sep !== null && sep !== undefined && isFinite(sep) && (S.minSepSeen === null || sep < S.minSepSeen)) {
        S.minSepSeen = sep;
      }
      S.seqCount += 1;  // records received so far (the arrays keep the last MAXPTS)
    }
    if (S.t.length > MAXPTS) {
      var cut = S.t.length - MAXPTS;
      ["t", "phase", "pos", "err", "minsep"].forEach(function (f) { S[f].splice(0, cut); });
    }
    if (k.t_engage_s !== undefined && k.t_engage_s !== null) S.tEngage = k.t_engage_s;
    if (d.seq !== undefined) S.seq = d.seq;
    S.events = d.events || S.events;
    S.links = d.links || S.links;
    S.summary = d.summary || S.summary;
    S.separation = d.separation || S.separation;  // the report: the run's true minimum (the summary's)
    S.live = d.live;
  }

  function formation() {
    var m = S.meta, n = S.pos.length, traces = [];
    if (!n) return;
    var last = S.pos[n - 1], tLast = S.t[n - 1];
    var i0 = 0;
    if (S.live) { while (i0 < n - 1 && S.t[i0] < tLast - TRAIL_S) i0++; }
    else { while (i0 < n - 1 && S.phase[i0] === "assemble") i0++; }  // the report: tracks from the run-up on
    var slotsX = m.slots_m.map(function (s) { return s[1]; }), slotsY = m.slots_m.map(function (s) { return s[0]; });
    traces.push({ x: slotsX, y: slotsY, mode: "markers", name: "target slots", hoverinfo: "name",
                  marker: { symbol: "circle-open", size: 16, color: "#555", line: { width: 2 } } });
    var nv = m.names.length, many = nv > LEGEND_MAX;
    m.names.forEach(function (name, v) {
      var xs = [], ys = [];
      for (var i = i0; i < n; i++) {
        var p = S.pos[i], l = p[0];
        if (p[v] && l && p[v][0] !== null && l[0] !== null) { xs.push(p[v][1] - l[1]); ys.push(p[v][0] - l[0]); }
      }
      var c = color(v, nv);
      traces.push({ x: xs, y: ys, mode: "lines", name: name + " trail", showlegend: false,
                    line: { color: c, width: many ? 1 : 1.5 }, opacity: 0.6, hoverinfo: "skip" });
      // many vehicles: no legend (the markers carry their ids), smaller markers and labels
      traces.push({ x: [last[v][1] - last[0][1]], y: [last[v][0] - last[0][0]], mode: "markers+text", name: name,
                    text: [v === 0 ? name : shortName(name, nv)], textposition: "top center", showlegend: !many,
                    textfont: { size: many ? 9 : 12 }, hovertemplate: name + "<extra></extra>",
                    marker: { size: many ? 8 : 12, color: c, symbol: v === 0 ? "diamond" : "circle" } });
    });
    Plotly.react("formation", traces, {
      title: { text: "formation (relative to the leader)", font: { size: 13 } },
      margin: { l: 45, r: 10, t: 30, b: 35 }, xaxis: { title: "east (m)", zeroline: false },
      yaxis: { title: "north (m)", scaleanchor: "x", zeroline: false }, legend: { orientation: "h", y: -0.2 },
      uirevision: "formation" }, { displaylogo: false, responsive: true });
  }

  function t0() { return (S.tEngage !== null && isFinite(S.tEngage)) ? S.tEngage : (S.t.length ? S.t[0] : 0); }

  // live: the new points are appended (Plotly.extendTraces, the last LIVE_POINTS kept); a full redraw only when the
  // time origin moves (the formation engaged) or in the report
  var LIVE_POINTS = 900, drawnUpTo = {}, drawnOrigin = {};
  function errors(div, base, unit, what) {
    var m = S.meta, z = t0(), n = S.t.length, nf = m.follower_ids.length;
    function column(from, i, a) { return S.err.slice(from).map(function (e) { return e[i] ? e[i][base + a] : null; }); }
    var from = drawnUpTo[div] === undefined ? -1 : S.t.length - (S.seqCount - drawnUpTo[div]);
    if (S.live && drawnOrigin[div] === z && from >= 0 && from <= n) {
      if (from === n) return;
      var xs = S.t.slice(from).map(function (t) { return t - z; }), X = [], Y = [], idx = [];
      for (var i = 0; i < nf; i++) for (var a = 0; a < 2; a++) { X.push(xs); Y.push(column(from, i, a)); idx.push(2 * i + a); }
      Plotly.extendTraces(div, { x: X, y: Y }, idx, LIVE_POINTS);
      drawnUpTo[div] = S.seqCount;
      return;
    }
    var i0 = S.live ? Math.max(0, n - LIVE_POINTS) : 0, traces = [];
    var xs0 = S.t.slice(i0).map(function (t) { return t - z; });
    var nv = m.names.length, grouped = nf > 2;  // a swarm: one legend entry per follower (x solid, y dashed)
    m.follower_ids.forEach(function (fid, i) {
      ["x", "y"].forEach(function (ax, a) {
        traces.push({ x: xs0, y: column(i0, i, a), mode: "lines", name: what + fid + " " + ax,
                      legendgroup: grouped ? String(fid) : undefined, showlegend: !grouped || a === 0,
                      line: { color: color(i + 1, nv), dash: a ? "dash" : "solid",
                              width: nf > LEGEND_MAX ? 1 : 1.3 } });
      });
    });
    if (grouped) traces.forEach(function (t) { if (t.showlegend) t.name = t.name.replace(/ x$/, ""); });
    var engaged = S.tEngage !== null && isFinite(S.tEngage);
    Plotly.react(div, traces, {
      title: { text: (base ? "velocity" : "spacing") + " error (" + unit + ") per follower" +
                     (grouped ? " (x solid, y dashed)" : ""), font: { size: 12 } },
      margin: { l: 45, r: 10, t: 26, b: 40 }, autosize: true,
      xaxis: { title: { text: engaged ? "time since the formation engaged (s); before 0: assembly and run-up"
                                      : "time since the first record (s); assembling", font: { size: 10 } } },
      legend: { font: { size: 9 } }, uirevision: div }, { displaylogo: false, responsive: true });
    drawnUpTo[div] = S.seqCount;
    drawnOrigin[div] = z;
  }

  var linksDrawn = null;
  function within(h) {  // the observed P[delay <= tau]; -1 when there is none (sorts first: the weakest)
    return (h.within_tau === null || h.within_tau === undefined || !isFinite(h.within_tau)) ? -1 : h.within_tau;
  }
  var MATRIX_SCALE = [[0, "#b2182b"], [0.5, "#f4a582"], [0.8, "#fee08b"], [0.9, "#a6d96a"], [1, "#1a9850"]];
  // a few links: all of them, by name; a swarm's N(N-1)-sized graph: the table weakest first (scrolling), the chart
  // the weakest LINK_BARS, and a matrix of every link (who listens to whom, how reliably)
  function linkOrder(names) {
    if (names.length <= LINK_BARS) return names;
    return names.slice().sort(function (a, b) { return within(S.links[a]) - within(S.links[b]) || (a < b ? -1 : 1); });
  }
  function linkMatrix(names) {
    var div = el("linkmatrix");
    if (names.length <= LINK_BARS) { div.style.display = "none"; return; }
    div.style.display = "";
    var ends = names.map(function (nm) { return nm.split("->"); }), ids = {};
    ends.forEach(function (e) { ids[e[0]] = 1; ids[e[1]] = 1; });
    var order = Object.keys(ids).sort(function (a, b) { return (+a) - (+b) || (a < b ? -1 : 1); });
    var at = {}; order.forEach(function (id, k) { at[id] = k; });
    var z = order.map(function () { return order.map(function () { return null; }); });
    var txt = order.map(function () { return order.map(function () { return ""; }); });
    names.forEach(function (nm, k) {
      var h = S.links[nm], e = ends[k], w = within(h);
      z[at[e[1]]][at[e[0]]] = w < 0 ? null : w;
      txt[at[e[1]]][at[e[0]]] = nm + ": " + fmt(h.within_tau, 3) + (h.lemma1 ? " (exact " + fmt(h.lemma1.exact, 3) +
        " at " + fmt(h.lemma1.distance_m, 1) + " m)" : "");
    });
    Plotly.react("linkmatrix", [{ type: "heatmap", x: order, y: order, z: z, text: txt, hoverinfo: "text",
      zmin: 0, zmax: 1, colorscale: MATRIX_SCALE, xgap: 1, ygap: 1,
      colorbar: { title: { text: "≤ τ", side: "right" }, thickness: 10 } }],
      { title: { text: "every link: P[delay ≤ τ], receiver (row) from sender (column); blank: not a link",
                 font: { size: 11 } }, margin: { l: 40, r: 10, t: 26, b: 40 },
        xaxis: { title: { text: "sender", font: { size: 10 } }, type: "category", tickfont: { size: 9 } },
        yaxis: { title: { text: "receiver", font: { size: 10 } }, type: "category", autorange: "reversed",
                 tickfont: { size: 9 } },
        uirevision: "linkmatrix" }, { displaylogo: false, responsive: true });
  }
  function links() {
    var key = JSON.stringify(S.links);
    if (key === linksDrawn) return;  // the links' figures change about once a second
    linksDrawn = key;
    var names = linkOrder(Object.keys(S.links).sort()), body = el("linktable").tBodies[0];
    // no delayed links: one line instead of an empty chart (live, they may still come: the first after a second)
    el("linkpanel").classList.toggle("nolinks", !names.length);
    el("nolinks").textContent = S.live ? "Link delays: none received yet (none come if this run has no delay shim)."
                                       : "Link delays: no delay shim in this run (no link delays were recorded).";
    if (!names.length) return;
    var many = names.length > LINK_BARS, bars = names.slice(0, LINK_BARS);
    el("linkscroll").classList.toggle("many", many);
    el("linknote").textContent = many ? names.length + " links, weakest first (lowest observed P[delay ≤ τ]); " +
      "the chart: the weakest " + LINK_BARS + ", the matrix: all" : "";
    var obs = [], se = [], apx = [], ex = [];
    var rows = names.map(function (nm, k) {
      var h = S.links[nm], l1 = h.lemma1;
      if (k < LINK_BARS) {
        obs.push(h.within_tau); se.push(3 * (h.within_tau_stderr || 0));
        apx.push(l1 ? l1.approx : null); ex.push(l1 ? l1.exact : null);
      }
      return "<tr><td>" + nm + "</td><td>" + h.count + "</td><td>" + ms(h.median_delay_s) + "</td><td>" +
        ms(h.p95_delay_s) + "</td><td>" + fmt(h.within_tau, 4) + " ± " + fmt(h.within_tau_stderr, 4) + "</td><td>" +
        (l1 ? fmt(l1.approx, 4) + " / " + fmt(l1.exact, 4) + " at " + fmt(l1.distance_m, 2) + " m" : "n/a") +
        "</td><td>" + h.dropped + "</td><td>" + h.late + "</td><td>" + ms(h.worst_delay_s) + "</td></tr>";
    });
    body.innerHTML = rows.join("") || "<tr><td colspan=9>no delayed links in this run (pass-through)</td></tr>";
    var tau = S.meta.tau_max_s;
    Plotly.react("links", [
      { type: "bar", x: bars, y: obs, name: "observed (± 3σ)", error_y: { type: "data", array: se, visible: true } },
      { type: "bar", x: bars, y: apx, name: "Lemma 1" },
      { type: "bar", x: bars, y: ex, name: "exact (Nakagami)" }
    ], { title: { text: (many ? "the weakest " + bars.length + " of " + names.length + " links" : "per link") +
                        ": P[delay ≤ " + (tau ? (tau * 1e3).toFixed(1) + " ms" : "τ") + "]", font: { size: 12 } },
         barmode: "group", yaxis: { range: [0, 1.05] }, margin: { l: 40, r: 10, t: 26, b: 30 },
         xaxis: { type: "category" },
         legend: { orientation: "h", y: -0.15 }, uirevision: "links" }, { displaylogo: false, responsive: true });
    linkMatrix(names);
  }

  function status() {
    var n = S.t.length;
    if (n) {
      el("phase").textContent = S.summary ? S.summary.outcome : S.phase[n - 1];
      var eng = S.tEngage !== null && isFinite(S.tEngage);
      el("clock").textContent = eng ? fmt(S.t[n - 1] - S.tEngage, 2) + " s since the formation engaged"
                                    : fmt(S.t[n - 1] - S.t[0], 2) + " s (assembling)";
      // the header's minimum is the run's (report: the summary's; live: the lowest of the records received);
      // the last tick's separation is labelled as such
      var sep = S.separation;
      if (sep && sep.min_m !== null && sep.min_m !== undefined) {
        el("minsep").textContent = fmt(sep.min_m, 3);
        el("minsepnote").textContent = "(" + sep.of + ")";
      } else {
        el("minsep").textContent = fmt(S.minSepSeen, 2);
        el("minsepnote").textContent = S.live ? "(lowest so far, of the records this page received)"
                                              : "(lowest of the records shown)";
      }
      el("lastseplabel").textContent = (S.live ? "separation at the latest tick" : "separation at the last tick") +
        (sep && sep.tick_kind ? " (" + sep.tick_kind + ")" : "");
      el("lastsep").textContent = fmt(S.minsep[n - 1], 2);
    }
    var evKey = S.events.length + ":" + S.tEngage + ":" + (S.events.length ? S.events[S.events.length - 1].join(" ") : "");
    if (evKey !== eventsDrawn) {
      // the numbers (outside markers) sit in the list's padding, which its overflow clips: room for every digit
      el("events").style.paddingLeft = (String(Math.max(1, S.events.length)).length + 1.6) + "ch";
      el("events").innerHTML = S.events.map(function (e) {
        var txt = String(e[1]).replace(/&/g, "&amp;").replace(/</g, "&lt;");
        var eng = S.tEngage !== null && isFinite(S.tEngage), t = eng ? e[0] - S.tEngage : e[0];
        return "<li" + (GUARD.test(txt) ? ' class="guard"' : "") + ">" + (eng && t >= 0 ? "+" : "") + fmt(t, 2) +
          " s: " + txt + "</li>";
      }).join("");
    }
    eventsDrawn = evKey;
    el("eventsnote").textContent = (S.tEngage !== null && isFinite(S.tEngage)) ? "(s since the formation engaged)"
                                                                               : "(s on the bridge's clock)";
    if (S.summary) {
      var s = S.summary, keys = Object.keys(s).filter(function (k) { return typeof s[k] !== "object" || s[k] === null; });
      el("summary").innerHTML = "<b>Summary</b><table id='summarytable'>" + keys.map(function (k) {
        var v = s[k];
        var txt = typeof v === "number" ? (Number.isInteger(v) ? String(v) : fmt(v, 3)) : (v === null ? "n/a" : v);
        return "<tr><td>" + k + "</td><td>" + txt + "</td></tr>";
      }).join("") + "</table>";
    }
  }

  function timed(name, f) { var t = performance.now(); f(); view.parts[name] = Math.round(performance.now() - t); }

  function draw() {
    if (!S.meta) return;
    var tDraw = performance.now();
    view.parts = view.parts || {};
    // live, on a busy machine's software-rendered browser a full redraw can take longer than a poll period: the
    // formation and the status line redraw on every update (10 Hz), the error plots every ERRORS_MS, the links
    // when their figures change
    timed("formation", formation);
    timed("status", status);
    if (!S.live || tDraw - lastErrors >= ERRORS_MS) {
      lastErrors = tDraw;
      timed("spacing", function () { errors("spacing", 0, "m", "δ1"); });
      timed("velocity", function () { errors("velocity", 2, "m/s", "z"); });
    }
    timed("links", links);
    view.updates += 1;
    view.stamps.push(performance.now());  // when each redraw happened (the last 50): the update rate
    if (view.stamps.length > 50) view.stamps.shift();
    view.lastT = S.t.length ? S.t[S.t.length - 1] : null;
    view.drawMs = performance.now() - tDraw;
  }

  function poll() {
    var started = performance.now();
    fetch("/api/state?since=" + S.seq, { cache: "no-store" })
      .then(function (r) { if (!r.ok) throw new Error("HTTP " + r.status); return r.json(); })
      .then(function (d) { merge(d); draw(); el("conn").textContent = "live"; })
      .catch(function (e) { view.errors += 1; el("conn").textContent = "not connected (" + e.message + ")"; })
      .then(function () { setTimeout(poll, Math.max(0, POLL_MS - (performance.now() - started))); });
  }

  if (window.MAVSWARM_DATA) { merge(window.MAVSWARM_DATA); draw(); el("conn").textContent = "report"; }
  else { poll(); }
})();
