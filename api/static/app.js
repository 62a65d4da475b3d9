/* rvefarm dashboard: polls the REST API (GET /runs, /runs/{id}, /runs/{id}/curves, /runs/{id}/detq)
 * and redraws without reloading; submits, cancels and resumes runs. Plots use plot.js (same package). No external scripts.
 */
(function () {
  "use strict";

  const TERMINAL = new Set(["finished", "failed", "cancelled"]);
  const MAX_GP_SERIES = 64;
  const $ = id => document.getElementById(id);
  const state = {
    period: 1500, selected: null, runs: new Map(), rows: new Map(),
    fetchedKey: null, tokenRequired: false,
  };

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
    if (location.hash !== "#run=" + id) history.replaceState(null, "", "#run=" + id);
    for (const [rid, tr] of state.rows) tr.classList.toggle("selected", rid === id);
    refreshDetail();
  }

  function strainAxis(run, curves) {
    const E = curves.E || [];
    if (run.scene === "shear") return {x: E.map(e => e && e[0][1]), label: "E_xy = γ (nominal shear strain)"};
    return {x: E.map(e => e && e[1][1]), label: "E_yy (nominal, tension +)"};
  }

  function stressSeries(run, curves, dashed) {
    const ax = strainAxis(run, curves);
    const S = curves.sigma || [];
    const comp = run.scene === "shear" ? [["σ_xy", 0, 1], ["σ_yy", 1, 1]] : [["σ_yy", 1, 1], ["σ_xx", 0, 0]];
    const colors = ["#2563eb", "#dc2626"];
    return comp.map(([name, i, j], k) => ({
      label: dashed ? name + " twin" : name, x: ax.x, y: S.map(s => s && s[i][j]),
      color: colors[k], dash: dashed ? [5, 4] : null,
    }));
  }

  function drawCurves(run, data) {
    const curves = data.curves || {}, twin = data.twin;
    const ax = strainAxis(run, curves);
    let series = stressSeries(run, curves, false);
    if (twin) series = series.concat(stressSeries(run, twin, true));
    Plot.draw($("plot-stress"), {title: "stress–strain", xlabel: ax.label, ylabel: "σ [N/m] (tension +)", series: series});
    const vol = [{label: "E_v FE2", x: ax.x, y: curves.E_v || [], color: "#16a34a"}];
    if (twin) vol.push({label: "E_v twin", x: strainAxis(run, twin).x, y: twin.E_v || [], color: "#16a34a", dash: [5, 4]});
    Plot.draw($("plot-volume"), {title: "volumetric strain", xlabel: ax.label, ylabel: "E_v = det F − 1 (dilation +)",
                                 series: vol, zeroLine: true});
  }

  function drawDetq(detq) {
    const mins = detq.min || [], unstable = detq.unstable || [];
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
    // one value, one per step or one per step and Gauss point: show the latest, largest
    if (Array.isArray(band)) band = band.length ? band[band.length - 1] : null;
    if (Array.isArray(band)) band = band.filter(v => typeof v === "number").reduce((a, b) => Math.max(a, b), -Infinity);
    const nb = (typeof band === "number" && isFinite(band)) ? ` (noise band ${band.toExponential(1)})` : "";
    const nUnstable = unstable.length ? unstable[unstable.length - 1].filter(Boolean).length : 0;
    Plot.draw($("plot-detq"), {
      title: `min det Q per Gauss point${nb}` + (nGp > gps.length ? `, lowest ${gps.length} of ${nGp}` : ""),
      xlabel: detq.load && detq.load.length === nSteps ? "load" : "step", ylabel: "min_θ det Q",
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
      state.fetchedKey = key;
    } catch (e) { /* next poll retries */ }
  }

  // ---- polling -----------------------------------------------------------------------------
  async function refresh() {
    const pill = $("service-status");
    try {
      const data = await api("/runs");
      renderRuns(data.runs);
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
