/* rvefarm dashboard: polls the REST API (GET /runs, /runs/{id}, /runs/{id}/curves, /runs/{id}/detq,
 * /runs/{id}/fields; /runs/{id}/cell on a click on a Gauss point)
 * and redraws without reloading; submits, cancels and resumes runs. Plots use plot.js (same package). No external scripts.
 */
(function () {
  "use strict";

  const TERMINAL = new Set(["finished", "failed", "cancelled"]);
  const LIST_LIMIT = 200;  // runs listed on the dashboard, newest first
  const MAX_GP_SERIES = 64;
  const $ = id => document.getElementById(id);
  const state = {
    period: 1500, selected: null, runs: new Map(), rows: new Map(),
    fetchedKey: null, tokenRequired: false,
    // the specimen view: the step shown (null: follow the last committed one), its fields, the
    // Gauss points' places on the canvas (for a click), the last curves drawn (for redraws)
    spec: {step: null, fields: null, places: [], steps: 0},
    last: null,
  };

  function compressionPositive() { return $("compression-positive").checked; }

  const EXAMPLE = {
    name: "oedometer-nh", scene: "oedometer", platen: "smooth", sigma0: 1.0e5,
    mesh: {width: 0.1, height: 0.1, nx: 1, ny: 1},
    loading: {strain: 0.01, steps: 10},
    material: {kind: "neo-hookean", "neo-hookean": {shear_modulus: 2.0e7, bulk_modulus: 5.0e7}},
  };

  function token() { return $("token").value.trim(); }

  async function api(path, opts) {
    opts = opts || {};
    const ctl = new AbortController();
    const timer = setTimeout(() => ctl.abort(), 10000);
    const headers = Object.assign({"Accept": "application/json"}, opts.headers || {});
    if (opts.body !== undefined) headers["Content-Type"] = "application/json";
    if (opts.auth && token()) headers["Authorization"] = "Bearer " + token();
    try {
      const r = await fetch(path, {method: opts.method || "GET", headers: headers, signal: ctl.signal,
                                   body: opts.body === undefined ? undefined : JSON.stringify(opts.body)});
      const data = await r.json().catch(() => null);
      if (!r.ok) {
        const err = new Error(describe(data && data.detail, r.status));
        err.status = r.status;
        throw err;
      }
      return data;
    } finally { clearTimeout(timer); }
  }

  function describe(detail, code) {
    if (Array.isArray(detail)) {
      return detail.map(d => (d.loc || []).filter(p => p !== "body").join(".") + ": " + d.msg).join("; ");
    }
    return (detail ? String(detail) : "HTTP " + code);
  }

  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function fmtNum(v, digits) { return (typeof v === "number" && isFinite(v)) ? v.toFixed(digits) : "–"; }

  // ---- runs table --------------------------------------------------------------------------
  // progress is the load fraction reached (GET /runs/{id} "progress"): cut-backs add records,
  // not load, so the records are shown beside it, not as the bar
  function fmtEta(s) {
    if (typeof s !== "number" || !isFinite(s)) return "";
    if (s < 90) return `${Math.round(s)} s`;
    if (s < 5400) return `${Math.round(s / 60)} min`;
    return `${(s / 3600).toFixed(1)} h`;
  }

  function progressBar(run) {
    const pct = 100 * (run.progress || 0);
    const bar = el("div", {"class": "bar " + run.status, "role": "progressbar",
                           "aria-valuemin": "0", "aria-valuemax": "100",
                           "aria-valuenow": pct.toFixed(0)});
    const fill = el("div");
    fill.style.width = pct.toFixed(1) + "%";
    bar.appendChild(fill);
    const eta = TERMINAL.has(run.status) ? "" : fmtEta(run.eta_s);
    bar.appendChild(el("span", {}, `${pct.toFixed(0)} %` + (eta ? ` · ${eta} left` : "")));
    bar.title = `load ${pct.toFixed(1)} % (strain ${fmtNum(run.strain, 4)}), ${run.step} records, ${run.cutbacks || 0} cut-backs`;
    return bar;
  }

  function renderRow(run) {
    let tr = state.rows.get(run.id);
    if (!tr) {
      tr = el("tr", {"data-run": run.id});
      tr.addEventListener("click", ev => { if (ev.target.tagName !== "BUTTON") select(run.id); });
      state.rows.set(run.id, tr);
    }
    tr.replaceChildren();
    tr.appendChild(el("td", {"class": "run-id"}, run.id));
    tr.appendChild(el("td", {}, run.name));
    tr.appendChild(el("td", {}, run.scene));
    const st = el("td"); st.appendChild(el("span", {"class": "status " + run.status}, run.status)); tr.appendChild(st);
    const pr = el("td"); pr.appendChild(progressBar(run)); tr.appendChild(pr);
    tr.appendChild(el("td", {}, TERMINAL.has(run.status) ? "–" : String(run.newton_iteration)));
    tr.appendChild(el("td", {}, `${run.tasks_done}/${run.tasks_submitted}`));
    tr.appendChild(el("td", {}, fmtNum(run.wall_time_s, 1)));
    const act = el("td");
    if (!TERMINAL.has(run.status)) {
      const b = el("button", {"type": "button", "class": "cancel"}, "cancel");
      b.addEventListener("click", () => cancel(run.id));
      act.appendChild(b);
    } else if (run.status === "failed" || run.status === "cancelled") {
      const b = el("button", {"type": "button", "class": "resume"}, "resume");
      b.addEventListener("click", () => resume(run.id));
      act.appendChild(b);
    }
    tr.appendChild(act);
    tr.classList.toggle("selected", run.id === state.selected);
    return tr;
  }

  function renderRuns(runs) {
    const body = $("runs-body");
    runs.sort((a, b) => (b.created - a.created) || (a.id < b.id ? -1 : 1));
    const rows = runs.map(renderRow);
    body.replaceChildren(...rows);
    $("no-runs").hidden = runs.length > 0;
    state.runs = new Map(runs.map(r => [r.id, r]));
  }

  async function cancel(id) {
    try {
      await api(`/runs/${encodeURIComponent(id)}`, {method: "DELETE", auth: true});
    } catch (e) {
      alert(`cancel ${id}: ${e.message}` + (e.status === 401 ? " (enter the token)" : ""));
    }
    refresh();
  }

  // POST /runs/{id}/resume: from the last checkpoint, with solver options changed if given
  async function resume(id) {
    const text = window.prompt(`resume ${id} from its last checkpoint; solver options to change ` +
                               `(JSON, e.g. {"max_cutbacks": 4}; empty: none):`, "");
    if (text === null) return;
    let solver = {};
    if (text.trim()) {
      try { solver = JSON.parse(text); } catch (e) { alert(`resume ${id}: not valid JSON: ${e.message}`); return; }
    }
    try {
      await api(`/runs/${encodeURIComponent(id)}/resume`, {method: "POST", body: {solver: solver}, auth: true});
    } catch (e) {
      alert(`resume ${id}: ${e.message}` + (e.status === 401 ? " (enter the token)" : ""));
    }
    refresh();
  }

  async function submit() {
    const out = $("submit-result");
    let spec;
    try { spec = JSON.parse($("submit-spec").value); } catch (e) { out.textContent = "not valid JSON: " + e.message; return; }
    try {
      const r = await api("/runs", {method: "POST", body: spec, auth: true});
      out.textContent = "queued as " + r.id;
      select(r.id);
    } catch (e) { out.textContent = "refused: " + e.message; }
    refresh();
  }

  // ---- selected run ------------------------------------------------------------------------
  function select(id) {
    state.selected = id;
    state.fetchedKey = null;
    state.spec = {step: null, fields: null, places: [], steps: 0};
    $("cell-box").hidden = true;
    if (location.hash !== "#run=" + id) history.replaceState(null, "", "#run=" + id);
    for (const [rid, tr] of state.rows) tr.classList.toggle("selected", rid === id);
    refreshDetail();
  }

  function strainAxis(run, curves) {
    const E = curves.E || [];
    if (run.scene === "shear") return {x: E.map(e => e && e[0][1]), label: "E_xy = γ (nominal shear strain)"};
    return {x: E.map(e => e && e[1][1]), label: "E_yy (nominal, tension +)"};
  }

  // the sign of stresses and strains shown: continuum mechanics (tension +) or, with the switch,
  // geotechnics (compression +); shear strain and stress keep their sign
  function signed(v, sgn) { return (typeof v === "number") ? sgn * v : v; }

  function stressSeries(run, curves, dashed) {
    const ax = strainAxis(run, curves), sgn = compressionPositive() ? -1 : 1;
    const S = curves.sigma || [];
    const comp = run.scene === "shear" ? [["σ_xy", 0, 1, 1], ["σ_yy", 1, 1, sgn]] : [["σ_yy", 1, 1, sgn], ["σ_xx", 0, 0, sgn]];
    const colors = ["#2563eb", "#dc2626"];
    const xs = run.scene === "shear" ? 1 : sgn;
    return comp.map(([name, i, j, g], k) => ({
      label: dashed ? name + " twin" : name, x: ax.x.map(v => signed(v, xs)), y: S.map(s => s && g * s[i][j]),
      color: colors[k], dash: dashed ? [5, 4] : null,
    }));
  }

  function drawCurves(run, data) {
    const curves = data.curves || {}, twin = data.twin;
    const cp = compressionPositive(), sgn = cp ? -1 : 1;
    const ax = strainAxis(run, curves);
    const xlabel = (cp && run.scene !== "shear") ? ax.label.replace("tension +", "compression +").replace("E_yy", "−E_yy") : ax.label;
    let series = stressSeries(run, curves, false);
    if (twin) series = series.concat(stressSeries(run, twin, true));
    Plot.draw($("plot-stress"), {title: "stress–strain", xlabel: xlabel,
                                 ylabel: cp ? "−σ [N/m] (compression +)" : "σ [N/m] (tension +)", series: series});
    $("caption-stress").textContent = `Mean Cauchy stress against nominal strain (${cp ? "compression" : "tension"} positive; dashed: direct-DEM twin)`;
    const xs = run.scene === "shear" ? 1 : sgn;
    const vol = [{label: "E_v FE2", x: ax.x.map(v => signed(v, xs)), y: (curves.E_v || []).map(v => signed(v, sgn)), color: "#16a34a"}];
    if (twin) vol.push({label: "E_v twin", x: strainAxis(run, twin).x.map(v => signed(v, xs)),
                        y: (twin.E_v || []).map(v => signed(v, sgn)), color: "#16a34a", dash: [5, 4]});
    Plot.draw($("plot-volume"), {title: "volumetric strain", xlabel: xlabel,
                                 ylabel: cp ? "−E_v (contraction +)" : "E_v = det F − 1 (dilation +)", series: vol, zeroLine: true});
    const pq = [{label: "FE2", x: curves.p || [], y: curves.q || [], color: "#9333ea"}];
    if (twin && twin.p) pq.push({label: "twin", x: twin.p, y: twin.q || [], color: "#9333ea", dash: [5, 4]});
    Plot.draw($("plot-pq"), {title: "stress path", xlabel: "p′ [N/m] (compression +)", ylabel: "q [N/m]", series: pq});
  }

  // ---- the specimen and a Gauss point's cell ------------------------------------------------
  function specimenOptions() {
    return {field: $("spec-field").value, magnify: parseFloat($("spec-mag").value) || 1};
  }

  function drawSpecimen() {
    const f = state.spec.fields;
    if (!f) return;
    state.spec.places = Specimen.draw($("plot-specimen"), f, specimenOptions());
    $("spec-step").max = String(Math.max(0, f.steps - 1));
    $("spec-step").value = String(f.step);
    $("spec-step-label").textContent = `${f.step} of ${f.steps - 1}` + (state.spec.step === null ? " (following)" : "");
  }

  async function refreshSpecimen(id) {
    const q = state.spec.step === null ? "" : `?step=${state.spec.step}`;
    try {
      const f = await api(`/runs/${encodeURIComponent(id)}/fields${q}`);
      if (id !== state.selected) return;
      state.spec.fields = f;
      drawSpecimen();
    } catch (e) { /* no committed step yet: nothing to draw */ }
  }

  async function showCell(ev) {
    const id = state.selected, f = state.spec.fields;
    if (!id || !f) return;
    const rect = ev.target.getBoundingClientRect(), mx = ev.clientX - rect.left, my = ev.clientY - rect.top;
    let best = -1, bd = 144;  // within 12 px
    state.spec.places.forEach(([x, y], k) => { const d = (x - mx) ** 2 + (y - my) ** 2; if (d < bd) { bd = d; best = k; } });
    if (best < 0) return;
    try {
      const c = await api(`/runs/${encodeURIComponent(id)}/cell?gauss_point=${best}&step=${f.step}`);
      $("cell-box").hidden = false;
      Specimen.drawCell($("plot-cell"), c);
    } catch (e) {
      $("cell-box").hidden = false;
      const cv = $("plot-cell"), ctx = cv.getContext("2d");
      ctx.clearRect(0, 0, cv.width, cv.height); ctx.fillStyle = "#66707a";
      ctx.fillText("no cell: " + e.message, 10, 20);
      cv.dataset.contacts = "0";
    }
  }

  function drawDetq(detq) {
    const raw = detq.min || [], unstable = detq.unstable || [];
    // det Q over each point's first value: its axis would read 3e15 against a noise band of 6e9
    const first = raw.length ? raw[0] : [];
    const mins = raw.map(r => (r || []).map((v, g) => (typeof v === "number" && first && first[g]) ? v / first[g] : null));
    const nSteps = mins.length;
    const load = (detq.load && detq.load.length === nSteps) ? detq.load : mins.map((_, k) => k);
    const nGp = nSteps ? Math.max(...mins.map(r => (r || []).length)) : 0;
    let gps = [...Array(nGp).keys()];
    if (nGp > MAX_GP_SERIES) {  // the lowest final det Q are the interesting ones
      const last = mins[nSteps - 1] || [];
      gps.sort((a, b) => (last[a] ?? Infinity) - (last[b] ?? Infinity));
      gps = gps.slice(0, MAX_GP_SERIES).sort((a, b) => a - b);
    }
    const series = gps.map(g => ({
      label: "gp " + g, x: load, y: mins.map(r => r ? r[g] : null),
      marks: unstable.map(r => !!(r && r[g])), width: 1.2,
    }));
    let band = detq.noise_band;
    // one value, one per step or one per step and Gauss point: show the latest, largest, relative
    // to the smallest first det Q (the plot's scale)
    if (Array.isArray(band)) band = band.length ? band[band.length - 1] : null;
    if (Array.isArray(band)) band = band.filter(v => typeof v === "number").reduce((a, b) => Math.max(a, b), -Infinity);
    const ref = (first || []).filter(v => typeof v === "number" && v !== 0).map(Math.abs);
    const rel = ref.length ? band / Math.min(...ref) : NaN;
    const nb = (typeof band === "number" && isFinite(rel)) ? ` (noise band ${rel.toExponential(1)} of det Q₀)` : "";
    const nUnstable = unstable.length ? unstable[unstable.length - 1].filter(Boolean).length : 0;
    Plot.draw($("plot-detq"), {
      title: `min det Q per Gauss point${nb}` + (nGp > gps.length ? `, lowest ${gps.length} of ${nGp}` : ""),
      xlabel: detq.load && detq.load.length === nSteps ? "load" : "step", ylabel: "min_θ det Q / det Q₀",
      series: series, zeroLine: true, empty: "no det Q yet (recorded at committed steps with a tangent)",
    });
    $("plot-detq").dataset.unstableNow = String(nUnstable);
  }

  function summary(run) {
    const parts = [`load ${(100 * (run.progress || 0)).toFixed(1)} % (strain ${fmtNum(run.strain, 4)})`,
                   `${run.step} records (${run.steps} planned steps), ${run.cutbacks || 0} cut-backs`];
    if (!TERMINAL.has(run.status) && fmtEta(run.eta_s)) parts.push(`about ${fmtEta(run.eta_s)} left`);
    if (!TERMINAL.has(run.status)) parts.push(`Newton iteration ${run.newton_iteration}`);
    parts.push(`tasks ${run.tasks_done}/${run.tasks_submitted} (deduplicated ${run.tasks_deduplicated}, retried ${run.tasks_retried})`);
    parts.push(`wall ${fmtNum(run.wall_time_s, 2)} s`);
    const t = Object.entries(run.timings || {}).filter(([, v]) => typeof v === "number");
    if (t.length) parts.push(t.map(([k, v]) => `${k} ${v.toPrecision(3)}`).join(", "));
    return parts.join(" · ");
  }

  async function refreshDetail() {
    const id = state.selected;
    if (!id || !state.runs.has(id)) { $("run-detail").hidden = true; return; }
    let run;
    try { run = await api(`/runs/${encodeURIComponent(id)}`); } catch (e) { return; }
    if (id !== state.selected) return;
    $("run-detail").hidden = false;
    $("detail-id").textContent = run.id + " · " + run.name + " (" + run.scene + ")";
    const st = $("detail-status"); st.textContent = run.status; st.className = "status " + run.status;
    $("detail-summary").textContent = summary(run);
    $("detail-error").hidden = !run.error; $("detail-error").textContent = run.error || "";
    const key = run.status + ":" + run.step + ":" + run.updated;
    if (key === state.fetchedKey) return;
    try {
      const [curves, detq] = await Promise.all([
        api(`/runs/${encodeURIComponent(id)}/curves`), api(`/runs/${encodeURIComponent(id)}/detq`)]);
      if (id !== state.selected) return;
      drawCurves(run, curves);
      drawDetq(detq);
      state.last = {run, curves};
      await refreshSpecimen(id);
      state.fetchedKey = key;
    } catch (e) { /* next poll retries */ }
  }

  // ---- polling -----------------------------------------------------------------------------
  async function refresh() {
    const pill = $("service-status");
    try {
      // the newest runs only: a store of thousands of runs is listed a page at a time
      const data = await api(`/runs?order=-created&limit=${LIST_LIMIT}`);
      renderRuns(data.runs);
      const more = $("runs-more");
      more.hidden = data.total <= data.runs.length;
      more.textContent = `the newest ${data.runs.length} of ${data.total} runs (GET /runs?offset=&limit= for the others)`;
      pill.textContent = "live"; pill.className = "pill ok";
      if (!state.selected && data.runs.length) {
        const running = data.runs.find(r => !TERMINAL.has(r.status));
        select((running || data.runs[0]).id);
      } else {
        await refreshDetail();
      }
    } catch (e) {
      pill.textContent = "unreachable"; pill.className = "pill bad";
    }
  }

  async function loop() {
    await refresh();
    setTimeout(loop, state.period);
  }

  async function init() {
    $("submit-spec").value = JSON.stringify(EXAMPLE, null, 2);
    $("submit-button").addEventListener("click", submit);
    $("token").value = sessionStorage.getItem("rvefarm-token") || "";
    $("token").addEventListener("change", () => sessionStorage.setItem("rvefarm-token", token()));
    $("token-box").addEventListener("submit", ev => ev.preventDefault());
    for (const [k, label] of Object.entries(Specimen.FIELDS)) $("spec-field").appendChild(el("option", {value: k}, label));
    $("spec-field").addEventListener("change", drawSpecimen);
    $("spec-mag").addEventListener("input", drawSpecimen);
    $("spec-step").addEventListener("input", () => {
      const v = parseInt($("spec-step").value, 10), max = parseInt($("spec-step").max, 10);
      state.spec.step = (v >= max && state.runs.has(state.selected) && !TERMINAL.has(state.runs.get(state.selected).status)) ? null : v;
      if (state.selected) refreshSpecimen(state.selected);
    });
    $("plot-specimen").addEventListener("click", showCell);
    $("compression-positive").addEventListener("change", () => { if (state.last) drawCurves(state.last.run, state.last.curves); });
    const m = /^#run=(.+)$/.exec(location.hash);
    if (m) state.selected = decodeURIComponent(m[1]);
    try {
      const info = await api("/info");
      state.period = Math.round(1000 * info.poll_interval_s);
      $("poll-period").textContent = String(info.poll_interval_s);
      state.tokenRequired = info.token_required;
      $("token-box").hidden = !info.token_required;
      if (info.dask_dashboard) { const a = $("dask-link"); a.href = info.dask_dashboard; a.hidden = false; }
    } catch (e) { /* the loop shows the service as unreachable */ }
    loop();
  }

  document.addEventListener("DOMContentLoaded", init);
})();
