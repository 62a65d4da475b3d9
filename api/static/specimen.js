/* The specimen and a Gauss point's cell on <canvas> (no dependencies).
 *
 *   Specimen.fields(f)                        -> {name: [per Gauss point]} from GET /runs/{id}/fields
 *   Specimen.draw(canvas, f, {field, magnify, compressionPositive})
 *       the deformed mesh (X + magnify u), elements coloured by the element mean of the field,
 *       Gauss points as dots in the same colours, unstable points as red crosses, the band
 *       direction (normal to the det Q minimum's normal) as a short line at every unstable point.
 *       Returns the Gauss points' canvas places (for picking one with the mouse).
 *   Specimen.drawCell(canvas, cell)           the discs and the force chains: a line per contact,
 *       its width proportional to the normal force.
 *
 * After drawing, the canvas carries data-elements, data-step, data-unstable, data-field (specimen)
 * and data-discs, data-contacts, data-step (cell), for tests.
 */
(function (global) {
  "use strict";

  const FIELDS = {
    detq_normalised: "det Q / det Q₀",
    E_v: "E_v = det F − 1",
    q_over_p: "q/p (sin φ mobilised)",
    sigma_yy: "σ_yy [N/m]",
    P_se_max: "standard error of P [N/m]",
    dem_steps: "DEM steps spent in the step",
  };

  function finite(v) { return typeof v === "number" && isFinite(v); }

  // per Gauss point, from F and P: sigma = P F^T / det F, then p, q of its symmetric part
  function fields(f) {
    const g = f.gauss || {}, out = {};
    const F = g.F || [], P = g.P || [];
    const n = (g.X || []).length;
    out.E_v = []; out.q_over_p = []; out.sigma_yy = []; out.p = []; out.q = [];
    for (let k = 0; k < n; k++) {
      const Fk = F[k], Pk = P[k];
      if (!Fk || !Pk) { out.E_v.push(null); out.q_over_p.push(null); out.sigma_yy.push(null); continue; }
      const J = Fk[0][0] * Fk[1][1] - Fk[0][1] * Fk[1][0];
      const s = [[0, 0], [0, 0]];
      for (let i = 0; i < 2; i++) for (let j = 0; j < 2; j++)
        s[i][j] = (Pk[i][0] * Fk[j][0] + Pk[i][1] * Fk[j][1]) / J;
      const sxy = 0.5 * (s[0][1] + s[1][0]);
      const p = -0.5 * (s[0][0] + s[1][1]);
      const q = Math.sqrt(0.25 * (s[0][0] - s[1][1]) ** 2 + sxy * sxy);
      out.E_v.push(J - 1); out.sigma_yy.push(s[1][1]); out.p.push(p); out.q.push(q);
      out.q_over_p.push(p !== 0 ? q / p : null);
    }
    out.detq_normalised = g.detq_normalised || new Array(n).fill(null);
    out.P_se_max = (g.P_se || []).map(m => m ? Math.max(...m.flat().map(Math.abs)) : null);
    if (!out.P_se_max.length) out.P_se_max = new Array(n).fill(null);
    out.dem_steps = g.dem_steps_gp || new Array(n).fill(null);
    return out;
  }

  // a blue-white-red ramp for fields that change sign (det Q), a viridis-like one otherwise
  function colour(t, diverging) {
    t = Math.min(1, Math.max(0, t));
    if (diverging) {
      const a = t < 0.5 ? [37, 99, 235] : [220, 38, 38], w = 1 - Math.abs(2 * t - 1);
      return `rgb(${Math.round(a[0] + (255 - a[0]) * w)},${Math.round(a[1] + (255 - a[1]) * w)},${Math.round(a[2] + (255 - a[2]) * w)})`;
    }
    const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
    const x = t * (stops.length - 1), i = Math.min(stops.length - 2, Math.floor(x)), u = x - i;
    const c = stops[i].map((v, k) => Math.round(v + (stops[i + 1][k] - v) * u));
    return `rgb(${c[0]},${c[1]},${c[2]})`;
  }

  function setup(canvas) {
    const ctx = canvas.getContext("2d");
    const dpr = global.devicePixelRatio || 1;
    const W = canvas.clientWidth || canvas.width, H = canvas.clientHeight || canvas.height;
    canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr);
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    ctx.font = "12px system-ui, sans-serif";
    return {ctx, W, H};
  }

  // a map from model coordinates to the canvas, y up, equal scales, inside a margin
  function frame(points, W, H, margin) {
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const [x, y] of points) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
    const s = Math.min((W - margin.l - margin.r) / Math.max(x1 - x0, 1e-30), (H - margin.t - margin.b) / Math.max(y1 - y0, 1e-30));
    const ox = margin.l + 0.5 * (W - margin.l - margin.r - s * (x1 - x0)), oy = margin.t + 0.5 * (H - margin.t - margin.b + s * (y1 - y0));
    return {px: x => ox + s * (x - x0), py: y => oy - s * (y - y0), s};
  }

  function draw(canvas, f, opts) {
    opts = opts || {};
    const name = opts.field || "detq_normalised", mag = finite(opts.magnify) ? opts.magnify : 1;
    const {ctx, W, H} = setup(canvas);
    const X = f.X || [], conn = f.connectivity || [], u = f.u || X.map(() => [0, 0]);
    const g = f.gauss || {};
    const vals = fields(f)[name] || [];
    const ok = vals.filter(finite);
    let lo = ok.length ? Math.min(...ok) : 0, hi = ok.length ? Math.max(...ok) : 1;
    const diverging = name === "detq_normalised";
    if (diverging) { const m = Math.max(Math.abs(lo), Math.abs(hi), 1e-30); lo = -m; hi = m; }
    if (hi === lo) { hi = lo + 1; }
    const cur = X.map((x, k) => [x[0] + mag * (u[k] ? u[k][0] : 0), x[1] + mag * (u[k] ? u[k][1] : 0)]);
    const margin = {l: 10, r: 90, t: 28, b: 10};
    const fr = frame(cur.concat(X), W, H, margin);
    ctx.fillStyle = "#1d232a";
    ctx.fillText(`${FIELDS[name] || name} · step ${f.step} (strain ${finite(f.strain) ? f.strain.toPrecision(3) : "–"})` +
                 (mag !== 1 ? ` · displacements ×${mag}` : ""), 10, 16);
    // the reference outline, then the deformed elements
    ctx.strokeStyle = "#c7ccd1"; ctx.setLineDash([3, 3]);
    for (const e of conn) {
      ctx.beginPath(); e.forEach((n, k) => (k ? ctx.lineTo : ctx.moveTo).call(ctx, fr.px(X[n][0]), fr.py(X[n][1]))); ctx.closePath(); ctx.stroke();
    }
    ctx.setLineDash([]);
    conn.forEach((e, el) => {
      const gv = [0, 1, 2, 3].map(k => vals[4 * el + k]).filter(finite);
      ctx.beginPath(); e.forEach((n, k) => (k ? ctx.lineTo : ctx.moveTo).call(ctx, fr.px(cur[n][0]), fr.py(cur[n][1]))); ctx.closePath();
      ctx.fillStyle = gv.length ? colour((gv.reduce((a, b) => a + b, 0) / gv.length - lo) / (hi - lo), diverging) : "#eef0f2";
      ctx.fill(); ctx.strokeStyle = "#1d232a"; ctx.lineWidth = 1; ctx.stroke();
    });
    // Gauss points at their current places: N(xi) of the element's current corners
    const C = 1 / Math.sqrt(3), XI = [[-C, -C], [C, -C], [C, C], [-C, C]];
    const places = [];
    conn.forEach(e => XI.forEach(([a, b]) => {
      const N = [(1 - a) * (1 - b), (1 + a) * (1 - b), (1 + a) * (1 + b), (1 - a) * (1 + b)].map(v => v / 4);
      places.push([N.reduce((s, v, k) => s + v * cur[e[k]][0], 0), N.reduce((s, v, k) => s + v * cur[e[k]][1], 0)]);
    }));
    let nUnstable = 0;
    const unstable = g.unstable || [], angle = g.detq_angle || [];
    const r = 4;
    const canvasPlaces = places.map(([x, y]) => [fr.px(x), fr.py(y)]);
    canvasPlaces.forEach(([cx, cy], k) => {
      ctx.beginPath(); ctx.arc(cx, cy, r, 0, 2 * Math.PI);
      ctx.fillStyle = finite(vals[k]) ? colour((vals[k] - lo) / (hi - lo), diverging) : "#ffffff";
      ctx.fill(); ctx.strokeStyle = "#1d232a"; ctx.lineWidth = 0.8; ctx.stroke();
      if (unstable[k]) {
        nUnstable++;
        ctx.strokeStyle = "#dc2626"; ctx.lineWidth = 2;
        ctx.beginPath(); ctx.moveTo(cx - r - 2, cy - r - 2); ctx.lineTo(cx + r + 2, cy + r + 2);
        ctx.moveTo(cx - r - 2, cy + r + 2); ctx.lineTo(cx + r + 2, cy - r - 2); ctx.stroke();
        if (finite(angle[k])) {  // the band runs normal to the det Q minimum's normal
          const L = 4 * r, dx = -Math.sin(angle[k]), dy = Math.cos(angle[k]);
          ctx.strokeStyle = "#7f1d1d"; ctx.lineWidth = 1.5;
          ctx.beginPath(); ctx.moveTo(cx - L * dx, cy + L * dy); ctx.lineTo(cx + L * dx, cy - L * dy); ctx.stroke();
        }
      }
    });
    // the colour bar
    const bx = W - 70, by = 30, bh = H - 60;
    for (let i = 0; i < bh; i++) { ctx.fillStyle = colour(1 - i / bh, diverging); ctx.fillRect(bx, by + i, 14, 1); }
    ctx.strokeStyle = "#1d232a"; ctx.lineWidth = 1; ctx.strokeRect(bx, by, 14, bh);
    ctx.fillStyle = "#1d232a";
    const lab = v => (Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-2 && v !== 0)) ? v.toExponential(2) : v.toPrecision(3);
    ctx.fillText(ok.length ? lab(hi) : "–", bx + 18, by + 8); ctx.fillText(ok.length ? lab(lo) : "–", bx + 18, by + bh);
    Object.assign(canvas.dataset, {elements: String(conn.length), step: String(f.step), unstable: String(nUnstable), field: name,
                                   places: JSON.stringify(canvasPlaces.map(([a, b]) => [Math.round(a), Math.round(b)]))});
    return canvasPlaces;
  }

  function drawCell(canvas, cell) {
    const {ctx, W, H} = setup(canvas);
    const h = cell.h, x = cell.x || [], rad = cell.radius || [];
    const corners = [[0, 0], [1, 0], [1, 1], [0, 1]].map(([a, b]) => [h[0][0] * a + h[0][1] * b, h[1][0] * a + h[1][1] * b]);
    const fr = frame(corners.concat(cell.b || []), W, H, {l: 10, r: 10, t: 28, b: 10});
    ctx.fillStyle = "#1d232a";
    ctx.fillText(`Gauss point ${cell.gauss_point}, cell ${cell.cell} · step ${cell.step} · ${(cell.fn || []).length} contacts carrying force`, 10, 16);
    ctx.strokeStyle = "#9ca3af"; ctx.setLineDash([4, 3]);
    ctx.beginPath(); corners.forEach(([a, b], k) => (k ? ctx.lineTo : ctx.moveTo).call(ctx, fr.px(a), fr.py(b))); ctx.closePath(); ctx.stroke();
    ctx.setLineDash([]);
    ctx.strokeStyle = "#9ca3af"; ctx.lineWidth = 0.6;
    x.forEach(([a, b], k) => { ctx.beginPath(); ctx.arc(fr.px(a), fr.py(b), Math.max(0.5, fr.s * rad[k]), 0, 2 * Math.PI); ctx.stroke(); });
    const fn = cell.fn || [], fmax = fn.length ? Math.max(...fn) : 1;
    ctx.strokeStyle = "#b91c1c"; ctx.lineCap = "round";
    fn.forEach((v, k) => {
      ctx.lineWidth = Math.max(0.3, 6 * v / fmax);
      ctx.beginPath(); ctx.moveTo(fr.px(cell.a[k][0]), fr.py(cell.a[k][1])); ctx.lineTo(fr.px(cell.b[k][0]), fr.py(cell.b[k][1])); ctx.stroke();
    });
    Object.assign(canvas.dataset, {discs: String(x.length), contacts: String(fn.length), step: String(cell.step)});
  }

  global.Specimen = {FIELDS, fields, draw, drawCell};
})(window);
