// ssgmt dashboard: the page. Talks only to its own origin: /ws (telemetry), /api/* (actions).
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const PLOTS = [
    { id: "p-disp", height: 260, series: [["desired_um", "desired", "#2563eb"],
      ["sensed_um", "sensed", "#16a34a"], ["reference_um", "reference (laser)", "#9333ea"]] },
    { id: "p-err", series: [["error_um", "error", "#dc2626"]] },
    { id: "p-cur", series: [["current_a", "command", "#ea580c"], ["current_meas_a", "measured", "#0891b2"]] },
    { id: "p-lockin", series: [["lockin_r_v", "R (V)", "#0f766e", "y"], ["lockin_theta_rad", "θ (rad)", "#a16207", "y2"]] },
    { id: "p-env", series: [["temperature_c", "temperature (°C)", "#be123c", "y"], ["force_n", "force (N)", "#4338ca", "y2"]] },
    { id: "p-timing", series: [["late_us", "late", "#7c3aed"], ["compute_us", "compute", "#0d9488"]] },
  ];
  const S = {
    t: [], min: {}, max: {}, bucket_s: 0.01, history_s: 60, window_s: 10, paused: false,
    zoomed: false, csrf: null, plots: [], hist: null, weights: null, state: null, fault: null,
    status: null, latency: [], updates: 0, ws: null, motion: [], drawPending: false, lastDraw: 0,
    drawMs: 0, draws: 0, axis: null, axes: {}, serverAge: [],
  };

  // -- plots --------------------------------------------------------------------------------------
  function width(el) { return Math.max(300, el.clientWidth - 4); }

  function envelopePlot(spec) {
    const el = $(spec.id);
    const series = [{ label: "t (s)", value: (u, v) => (v == null ? "–" : v.toFixed(3)) }];
    const bands = [];
    const axes = [{ label: "loop time (s)" }, { scale: "y", size: 70 }];
    let y2 = false;
    for (const [key, label, color, scale] of spec.series) {
      const sc = scale || "y";
      if (sc === "y2") y2 = true;
      const i = series.length;
      series.push({ label, stroke: color, width: 1, scale: sc, spanGaps: false });
      series.push({ label: label + " (min)", stroke: color, width: 1, scale: sc, spanGaps: false });
      bands.push({ series: [i, i + 1], fill: color + "40" });
    }
    if (y2) axes.push({ scale: "y2", side: 1, size: 70, grid: { show: false } });
    const opts = {
      width: width(el), height: spec.height || 180, series, bands, axes,
      scales: { x: { time: false }, y: { auto: true }, y2: { auto: true } },
      cursor: { drag: { x: true, y: false }, sync: { key: "ssgmt" } },
      legend: { live: false },
      hooks: { setSelect: [(u) => { if (u.select.width > 0) zoomTo(u); }] },
    };
    const keys = spec.series.map((s) => s[0]);
    const u = new uPlot(opts, [[], ...keys.flatMap(() => [[], []])], el);
    return { u, keys, el };
  }

  function zoomTo(src) {
    const min = src.posToVal(src.select.left, "x");
    const max = src.posToVal(src.select.left + src.select.width, "x");
    S.zoomed = true;
    for (const p of S.plots) {
      if (p.u !== src) p.u.setScale("x", { min, max });
    }
    showView();
  }

  function histPlot() {
    const el = $("p-hist");
    return new uPlot({
      width: width(el), height: 180,
      scales: { x: { time: false, distr: 3 }, y: { distr: 3 } },
      axes: [{ label: "µs" }, { size: 70 }], legend: { live: false },
      series: [{ label: "µs" },
        { label: "late", stroke: "#7c3aed", width: 1.5, paths: uPlot.paths.stepped({ align: 1 }) },
        { label: "compute", stroke: "#0d9488", width: 1.5, paths: uPlot.paths.stepped({ align: 1 }) }],
    }, [[], [], []], el);
  }

  function weightsPlot() {
    const el = $("p-weights");
    return new uPlot({
      width: width(el), height: 180, scales: { x: { time: false } },
      axes: [{ label: "tap" }, { size: 70 }], legend: { live: false },
      series: [{ label: "tap" }, { label: "Ĝ", stroke: "#2563eb", width: 1.5, points: { show: true } },
        { label: "C", stroke: "#dc2626", width: 1.5, points: { show: true } }],
    }, [[], [], []], el);
  }

  // -- data ------------------------------------------------------------------------------------------
  function reset(traces) {
    S.t = [];
    for (const c of traces) { S.min[c] = []; S.max[c] = []; }
  }

  function append(b) {
    if (!b || !b.t_s || !b.t_s.length) return;
    for (let i = 0; i < b.t_s.length; i++) S.t.push(b.t_s[i]);
    for (const c in b.min) {
      const mn = S.min[c] || (S.min[c] = []), mx = S.max[c] || (S.max[c] = []);
      for (let i = 0; i < b.t_s.length; i++) { mn.push(b.min[c][i]); mx.push(b.max[c][i]); }
    }
    const keep = Math.ceil(S.history_s / S.bucket_s);
    if (S.t.length > keep * 1.2) {
      const cut = S.t.length - keep;
      S.t.splice(0, cut);
      for (const c in S.min) { S.min[c].splice(0, cut); S.max[c].splice(0, cut); }
    }
    $("p-disp").dataset.points = String(S.t.length);
  }

  function lowerBound(arr, x) {
    let lo = 0, hi = arr.length;
    while (lo < hi) { const m = (lo + hi) >> 1; if (arr[m] < x) lo = m + 1; else hi = m; }
    return lo;
  }

  // Buckets merged (min of mins, max of maxes) to about one per pixel column: a 60 s window
  // draws as fast as a 2 s one.
  function merged(i0, cols) {
    const n = S.t.length - i0;
    const step = Math.max(1, Math.ceil(n / cols));
    const xs = [], out = {};
    for (let i = i0; i < S.t.length; i += step) xs.push(S.t[i]);
    for (const k in S.min) {
      const mn = S.min[k], mx = S.max[k], a = [], b = [];
      for (let i = i0; i < S.t.length; i += step) {
        let lo = null, hi = null;
        const end = Math.min(S.t.length, i + step);
        for (let j = i; j < end; j++) {
          if (mn[j] != null && (lo == null || mn[j] < lo)) lo = mn[j];
          if (mx[j] != null && (hi == null || mx[j] > hi)) hi = mx[j];
        }
        a.push(lo); b.push(hi);
      }
      out[k] = [b, a];
    }
    return [xs, out];
  }

  // Redraws wait for the next animation frame and back off when drawing is slow (a loaded
  // machine), so the page stays responsive; data keeps arriving at the server's rate.
  function redraw() {
    if (S.paused || S.zoomed || !S.t.length || S.drawPending) return;
    const now = performance.now();
    if (now - S.lastDraw < Math.max(30, 4 * S.drawMs)) {
      S.drawPending = true;
      setTimeout(() => { S.drawPending = false; redraw(); }, Math.max(30, 4 * S.drawMs) - (now - S.lastDraw));
      return;
    }
    S.drawPending = true;
    requestAnimationFrame(() => {
      S.drawPending = false;
      const t0 = performance.now();
      const t1 = S.t[S.t.length - 1];
      const i0 = lowerBound(S.t, t1 - S.window_s);
      const [xs, cols] = merged(i0, Math.max(200, S.plots[0].u.width));
      for (const p of S.plots) {
        const data = [xs];
        for (const k of p.keys) data.push(...(cols[k] || [[], []]));
        p.u.setData(data);
      }
      S.lastDraw = performance.now();
      S.drawMs = 0.8 * S.drawMs + 0.2 * (S.lastDraw - t0);
      S.draws++;
    });
  }

  function drawHist() {
    const h = S.hist;
    if (!h) return;
    const e = h.edges_us, xs = [], late = [], comp = [];
    for (let i = 1; i < e.length; i++) {
      xs.push(Math.sqrt(e[i - 1] * e[i]));
      late.push(h.late_us[i] || null);
      comp.push(h.compute_us[i] || null);
    }
    S.histPlot.setData([xs, late, comp]);
  }

  function drawWeights(m) {
    if (!m || !m.weights) return;
    const g = m.weights.g || [], c = m.weights.c || [];
    const n = Math.max(g.length, c.length);
    const xs = [...Array(n).keys()];
    S.weightsPlot.setData([xs, xs.map((i) => (i < g.length ? g[i] : null)),
      xs.map((i) => (i < c.length ? c[i] : null))]);
  }

  // -- text ------------------------------------------------------------------------------------------
  function fmt(v, d) { return v == null ? "–" : Number(v).toFixed(d === undefined ? 1 : d); }

  function showState() {
    const st = S.status || {};
    let state = S.state || st.state || "unknown";
    if (st.error) state = "daemon unavailable";
    $("state").textContent = state;
    $("banner").className = "banner state-" + (st.error ? "unavailable" : state);
    $("mode").textContent = S.mode || st.mode || "–";
    $("activity").textContent = st.activity || "–";
    $("rig").textContent = st.rig ? `rig ${st.rig}${st.simulated ? " (simulated)" : ""}` +
      (st.rate_hz ? ` · ${st.rate_hz} Hz` : "") : "";
    const faulted = state === "fault";
    if (faulted && st.fault) S.fault = st.fault;
    $("fault-banner").hidden = !faulted;
    $("fault-text").textContent = faulted ? (S.fault || "cause not yet known") : "";
    if (!faulted) S.fault = null;
  }

  function showStats(s) {
    if (!s || !s.loop) return;
    const l = s.loop;
    const lat = l.late_us || {}, com = l.compute_us || {};
    $("late-p50").textContent = fmt(lat.p50); $("late-p99").textContent = fmt(lat.p99);
    $("late-max").textContent = fmt(lat.max);
    $("comp-p50").textContent = fmt(com.p50); $("comp-p99").textContent = fmt(com.p99);
    $("comp-max").textContent = fmt(com.max);
    $("misses").textContent = l.overruns == null ? "–" : String(l.overruns);
    $("miss-fraction").textContent = l.miss_fraction == null ? "–" : Number(l.miss_fraction).toExponential(2);
    $("last-miss").textContent = l.last_miss_tick == null || l.last_miss_tick < 0 ? "none" :
      `tick ${l.last_miss_tick} (t = ${fmt(l.last_miss_t_s, 3)} s)`;
    $("ticks").textContent = l.ticks == null ? "–" : String(l.ticks);
  }

  function showLosses(x) {
    if (!x) return;
    $("seq-gaps").textContent = x.seq_gaps; $("seq-lost").textContent = x.seq_lost;
    $("lost-ticks").textContent = x.lost_ticks; $("daemon-dropped").textContent = x.daemon_dropped_ticks;
  }

  function describe(e) {
    const skip = new Set(["topic", "kind", "t_s", "t_wall"]);
    return Object.keys(e).filter((k) => !skip.has(k))
      .map((k) => `${k}=${typeof e[k] === "object" ? JSON.stringify(e[k]) : e[k]}`).join(" ");
  }

  function addEvents(evs) {
    const ol = $("events");
    for (const e of evs || []) {
      if (e.kind === "fault" && e.cause) S.fault = e.cause;
      const li = document.createElement("li");
      li.className = "ev-" + e.kind;
      li.textContent = `${fmt(e.t_s, 3)} s  ${e.kind}  ${describe(e)}`;
      ol.insertBefore(li, ol.firstChild);
      while (ol.childNodes.length > 200) ol.removeChild(ol.lastChild);
    }
  }

  // every axis's state (one button each: a click watches it); the picker lists the same
  function showAxes(axes) {
    if (!axes) return;
    S.axes = axes;
    const names = Object.keys(axes);
    const sel = $("axis");
    if (sel.options.length !== names.length) {
      sel.textContent = "";
      for (const n of names) {
        const o = document.createElement("option"); o.value = n; o.textContent = n; sel.appendChild(o);
      }
    }
    sel.value = S.axis;
    const nav = $("axes");
    nav.hidden = names.length < 2;
    // buttons kept and updated in place: one replaced under the pointer would lose its click
    const have = [...nav.querySelectorAll("button")].map((b) => b.dataset.axis);
    if (have.join("\u0000") !== names.join("\u0000")) {
      for (const b of nav.querySelectorAll("button")) b.remove();
      for (const n of names) {
        const b = document.createElement("button");
        b.type = "button"; b.dataset.axis = n;
        b.addEventListener("click", () => pickAxis(n));
        nav.appendChild(b);
      }
    }
    for (const b of nav.querySelectorAll("button")) {
      const n = b.dataset.axis, a = axes[n] || {}, st = a.state || "unknown";
      b.className = "state-" + st + (n === S.axis ? " current" : "");
      b.textContent = `${n}: ${st}` + (st === "fault" && a.fault ? ` (${a.fault})` : "");
      b.title = a.error || a.fault || "";
    }
  }

  function pickAxis(name) {
    if (name === S.axis) return;
    S.axis = name;
    S.latency = []; S.serverAge = []; S.fault = null; S.status = null; S.state = null; S.mode = null;
    if (S.ws) { S.ws.onclose = null; S.ws.close(); }
    connect();
  }

  function showView() {
    $("view").textContent = S.zoomed ? "zoomed (press live)" : S.paused ? "paused" : "live";
    $("pause").textContent = S.paused ? "resume" : "pause";
  }

  function showConn(text) {
    const lat = S.latency.slice(-250).sort((a, b) => a - b);
    const p99 = lat.length ? lat[Math.min(lat.length - 1, Math.floor(lat.length * 0.99))] : null;
    $("conn").textContent = text || `live · ${S.updates} updates` +
      (p99 == null ? "" : ` · tick→page p99 ${(p99 * 1000).toFixed(0)} ms`);
  }

  // -- messages --------------------------------------------------------------------------------------
  function onHello(m) {
    S.axis = m.axis; showAxes(m.axes); document.title = `ssgmt dashboard: axis ${m.axis}`;
    S.bucket_s = m.bucket_s; S.history_s = m.history_s; S.csrf = m.csrf; S.motion = m.motion || [];
    reset(m.traces);
    append(m.buckets);
    S.state = m.state; S.mode = m.mode; S.status = m.status;
    $("events").textContent = "";
    addEvents(m.events);
    showStats(m.stats);
    S.hist = m.hist; drawHist(); drawWeights(m.model); showLosses(m.losses);
    $("controls").hidden = !m.controls;
    $("readonly").hidden = !!m.controls;
    $("readonly").textContent = "read-only view" + (m.role ? ` (connected to the daemon as ${m.role})` : "");
    const sel = $("scenario");
    sel.textContent = "";
    for (const name of m.scenarios || []) {
      const o = document.createElement("option"); o.value = name; o.textContent = name; sel.appendChild(o);
    }
    const w = $("warnings");
    w.hidden = !(m.warnings && m.warnings.length);
    w.textContent = (m.warnings || []).join(" · ");
    showState(); redraw();
  }

  function onUpdate(m) {
    if (m.axis !== S.axis) return;  // a late update of the axis watched before
    S.updates++;
    if (m.axes) showAxes(m.axes);
    append(m.buckets);
    // tick → page: the age of the oldest tick this update carries
    if (m.buckets && m.t_wall_first) {
      S.latency.push(Date.now() / 1000 - m.t_wall_first);
      S.serverAge.push(m.t_wall_sent - m.t_wall_first);  // the part spent before leaving the server
    }
    if (S.latency.length > 5000) { S.latency.splice(0, 1000); S.serverAge.splice(0, 1000); }
    if (m.state) S.state = m.state;
    if (m.mode) S.mode = m.mode;
    if (m.status) S.status = m.status;
    addEvents(m.events);
    if (m.stats) showStats(m.stats);
    if (m.hist) { S.hist = m.hist; if (!S.paused) drawHist(); }
    if (m.model) drawWeights(m.model);
    showLosses(m.losses);
    showState();
    redraw();
    if (S.updates % 10 === 0) showConn();
  }

  function connect() {
    const q = S.axis ? "?axis=" + encodeURIComponent(S.axis) : "";
    const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" + q);
    S.ws = ws;
    ws.onopen = () => showConn("connected");
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === "hello") onHello(m);
      else if (m.type === "update") onUpdate(m);
      else if (m.type === "queue") $("queue-dropped").textContent = String(m.dropped);
    };
    ws.onclose = () => { showConn("disconnected: reconnecting…"); setTimeout(() => { if (S.ws === ws) connect(); }, 1000); };
  }

  // -- actions ---------------------------------------------------------------------------------------
  async function act(action) {
    const body = {};
    if (action === "setpoint") body.um = parseFloat($("setpoint-um").value);
    if (action === "track") body.scenario = $("scenario").value;
    if (S.motion.includes(action)) {
      const what = action === "setpoint" ? `setpoint ${body.um} µm` : action === "track" ?
        `track scenario ${body.scenario}` : action;
      if (!window.confirm(`axis ${S.axis}: ${what}: this moves the tool. Go?`)) return;
      body.confirm = true;
    }
    const out = $("action-result");
    try {
      const r = await fetch("/api/command/" + action + "?axis=" + encodeURIComponent(S.axis), {
        method: "POST", credentials: "same-origin",
        headers: { "Content-Type": "application/json", "X-CSRF-Token": S.csrf },
        body: JSON.stringify(body),
      });
      const j = await r.json();
      out.className = "result" + (j.ok ? "" : " error");
      out.textContent = j.ok ? `${action}: ${JSON.stringify(j.result)}` :
        `${action}: ${j.error.code}: ${j.error.message}`;
    } catch (e) {
      out.className = "result error"; out.textContent = `${action}: ${e}`;
    }
  }

  function save() {
    const u = S.plots[0].u;
    const t0 = u.scales.x.min, t1 = u.scales.x.max;
    if (t0 == null || t1 == null) return;
    const a = document.createElement("a");
    a.href = `/api/recording?t0_s=${t0}&t1_s=${t1}&format=${$("format").value}` +
      `&axis=${encodeURIComponent(S.axis)}`;
    a.download = "";
    document.body.appendChild(a); a.click(); a.remove();
  }

  function init() {
    S.plots = PLOTS.map(envelopePlot);
    S.histPlot = histPlot();
    S.weightsPlot = weightsPlot();
    $("window").addEventListener("change", (e) => { S.window_s = parseFloat(e.target.value); S.zoomed = false; const p = S.paused; S.paused = false; redraw(); S.paused = p; showView(); });
    $("pause").addEventListener("click", () => { S.paused = !S.paused; showView(); redraw(); });
    $("live").addEventListener("click", () => { S.paused = false; S.zoomed = false; showView(); redraw(); });
    $("save").addEventListener("click", save);
    for (const b of document.querySelectorAll("#controls button[data-action]")) {
      b.addEventListener("click", () => act(b.dataset.action));
    }
    window.addEventListener("resize", () => {
      for (const p of S.plots) p.u.setSize({ width: width(p.el), height: p.u.height });
    });
    window.ssgmtDashboard = {
      latency: () => S.latency.slice(), serverAge: () => S.serverAge.slice(), updates: () => S.updates, points: () => S.t.length,
      state: () => S.state, drawMs: () => S.drawMs, draws: () => S.draws,
      axis: () => S.axis, axes: () => S.axes, pick: pickAxis,
    };
    $("axis").addEventListener("change", (e) => pickAxis(e.target.value));
    showView();
    connect();
  }

  document.addEventListener("DOMContentLoaded", init);
})();
