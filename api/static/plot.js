/* A tiny line-plot library on <canvas>, served by the package (no CDN, no dependencies).
 *
 *   Plot.draw(canvas, {title, xlabel, ylabel, zeroLine, series: [
 *       {label, x: [...], y: [...], color, dash: [4, 3], marks: [bool...], width}]});
 *
 * null / NaN values break a line. Points whose `marks` entry is true get a red cross. After
 * drawing, the canvas carries data-series, data-points and data-marked (counts) for tests.
 */
(function (global) {
  "use strict";

  const PALETTE = ["#2563eb", "#dc2626", "#16a34a", "#9333ea", "#ea580c", "#0891b2", "#be185d",
                   "#4d7c0f", "#7c3aed", "#0f766e", "#a16207", "#1e3a8a", "#9f1239", "#365314",
                   "#155e75", "#6b21a8"];

  function finite(v) { return typeof v === "number" && isFinite(v); }

  function niceStep(span, target) {
    const raw = span / Math.max(1, target);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const f = raw / mag;
    return (f <= 1 ? 1 : f <= 2 ? 2 : f <= 5 ? 5 : 10) * mag;
  }

  function ticks(lo, hi, target) {
    const step = niceStep(hi - lo, target);
    const out = [];
    for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) {
      out.push(Math.abs(t) < step * 1e-9 ? 0 : t);
    }
    return out;
  }

  function fmt(v, span) {
    if (v === 0) return "0";
    const a = Math.abs(v);
    if (a >= 1e4 || a < 1e-3 || span < 1e-3) return v.toExponential(span / a < 1e-2 ? 3 : 1);
    return String(+v.toPrecision(4));
  }

  function bounds(series, key) {
    let lo = Infinity, hi = -Infinity;
    for (const s of series) for (const v of s[key] || []) if (finite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    if (lo === Infinity) return null;
    if (lo === hi) { const d = lo === 0 ? 1 : Math.abs(lo) * 0.05; lo -= d; hi += d; }
    const pad = (hi - lo) * 0.05;
    return [lo - pad, hi + pad];
  }

  function draw(canvas, opts) {
    const series = (opts.series || []).filter(s => s && s.x && s.y);
    const dpr = global.devicePixelRatio || 1;
    const W = canvas.clientWidth || canvas.width, H = canvas.clientHeight || canvas.height;
    if (canvas.width !== Math.round(W * dpr)) { canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr); }
    const g = canvas.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, W, H);
    g.font = "12px system-ui, sans-serif";
    g.fillStyle = "#1d232a";
    const m = {l: 84, r: 12, t: opts.title ? 24 : 10, b: 42};
    const pw = W - m.l - m.r, ph = H - m.t - m.b;
    if (opts.title) { g.textAlign = "center"; g.fillText(opts.title, m.l + pw / 2, 16); }

    let points = 0, marked = 0;
    const bx = bounds(series, "x"), by = bounds(series, "y");
    canvas.dataset.series = String(series.length);
    if (!bx || !by) {
      g.fillStyle = "#66707a"; g.textAlign = "center";
      g.fillText(opts.empty || "no data yet", m.l + pw / 2, m.t + ph / 2);
      canvas.dataset.points = "0"; canvas.dataset.marked = "0";
      return;
    }
    if (opts.zeroLine && by[0] > 0) by[0] = -0.05 * by[1];
    const X = v => m.l + (v - bx[0]) / (bx[1] - bx[0]) * pw;
    const Y = v => m.t + ph - (v - by[0]) / (by[1] - by[0]) * ph;

    // grid and tick labels
    g.strokeStyle = "#e5e7eb"; g.lineWidth = 1;
    g.textAlign = "center"; g.textBaseline = "top"; g.fillStyle = "#444";
    for (const t of ticks(bx[0], bx[1], 6)) {
      g.beginPath(); g.moveTo(X(t), m.t); g.lineTo(X(t), m.t + ph); g.stroke();
      g.fillText(fmt(t, bx[1] - bx[0]), X(t), m.t + ph + 4);
    }
    g.textAlign = "right"; g.textBaseline = "middle";
    for (const t of ticks(by[0], by[1], 6)) {
      g.beginPath(); g.moveTo(m.l, Y(t)); g.lineTo(m.l + pw, Y(t)); g.stroke();
      g.fillText(fmt(t, by[1] - by[0]), m.l - 4, Y(t));
    }
    g.strokeStyle = "#444"; g.strokeRect(m.l, m.t, pw, ph);
    if (opts.zeroLine && by[0] < 0 && by[1] > 0) {
      g.strokeStyle = "#111"; g.setLineDash([2, 2]);
      g.beginPath(); g.moveTo(m.l, Y(0)); g.lineTo(m.l + pw, Y(0)); g.stroke(); g.setLineDash([]);
    }
    // axis labels
    g.fillStyle = "#1d232a"; g.textAlign = "center"; g.textBaseline = "alphabetic";
    if (opts.xlabel) g.fillText(opts.xlabel, m.l + pw / 2, H - 6);
    if (opts.ylabel) { g.save(); g.translate(13, m.t + ph / 2); g.rotate(-Math.PI / 2); g.fillText(opts.ylabel, 0, 0); g.restore(); }

    // lines, then marks on top
    g.save(); g.beginPath(); g.rect(m.l, m.t, pw, ph); g.clip();
    series.forEach((s, k) => {
      const color = s.color || PALETTE[k % PALETTE.length];
      g.strokeStyle = color; g.fillStyle = color; g.lineWidth = s.width || 1.6; g.setLineDash(s.dash || []);
      g.beginPath();
      let pen = false;
      const n = Math.min(s.x.length, s.y.length);
      for (let i = 0; i < n; i++) {
        if (!finite(s.x[i]) || !finite(s.y[i])) { pen = false; continue; }
        points++;
        if (pen) g.lineTo(X(s.x[i]), Y(s.y[i])); else { g.moveTo(X(s.x[i]), Y(s.y[i])); pen = true; }
      }
      g.stroke(); g.setLineDash([]);
      if (n === 1 && finite(s.x[0]) && finite(s.y[0])) { g.beginPath(); g.arc(X(s.x[0]), Y(s.y[0]), 2.5, 0, 2 * Math.PI); g.fill(); }
    });
    g.strokeStyle = "#b91c1c"; g.lineWidth = 2;
    for (const s of series) {
      if (!s.marks) continue;
      for (let i = 0; i < Math.min(s.x.length, s.y.length); i++) {
        if (!s.marks[i] || !finite(s.x[i]) || !finite(s.y[i])) continue;
        const px = X(s.x[i]), py = Y(s.y[i]);
        g.beginPath(); g.moveTo(px - 4, py - 4); g.lineTo(px + 4, py + 4);
        g.moveTo(px - 4, py + 4); g.lineTo(px + 4, py - 4); g.stroke();
        marked++;
      }
    }
    g.restore();

    // legend (first entries only: a 16-point det Q plot would otherwise hide itself), in the
    // corner of the plot that holds the fewest data points
    const shown = series.filter(s => s.label).slice(0, opts.legendMax || 8);
    const more = series.filter(s => s.label).length > shown.length ? 1 : 0;
    if (shown.length) {
      const bw = 112, bh = 14 * (shown.length + more) + 4;
      const corners = [[m.l + pw - bw - 4, m.t + 2], [m.l + 4, m.t + 2],
                       [m.l + pw - bw - 4, m.t + ph - bh - 2], [m.l + 4, m.t + ph - bh - 2]];
      const inside = ([x0, y0]) => {
        let n = 0;
        for (const s of series) for (let i = 0; i < Math.min(s.x.length, s.y.length); i++) {
          if (!finite(s.x[i]) || !finite(s.y[i])) continue;
          const px = X(s.x[i]), py = Y(s.y[i]);
          if (px >= x0 && px <= x0 + bw && py >= y0 && py <= y0 + bh) n++;
        }
        return n;
      };
      let best = corners[0], fewest = Infinity;
      for (const c of corners) { const n = inside(c); if (n < fewest) { fewest = n; best = c; } }
      const [lx, ly] = best;
      g.fillStyle = "rgba(255, 255, 255, 0.85)"; g.fillRect(lx, ly, bw, bh);
      g.textAlign = "left"; g.textBaseline = "middle"; g.font = "11px system-ui, sans-serif";
      shown.forEach((s, k) => {
        const color = s.color || PALETTE[series.indexOf(s) % PALETTE.length];
        const y = ly + 9 + 14 * k, x = lx + 4;
        g.strokeStyle = color; g.lineWidth = 2; g.setLineDash(s.dash || []);
        g.beginPath(); g.moveTo(x, y); g.lineTo(x + 18, y); g.stroke(); g.setLineDash([]);
        g.fillStyle = "#1d232a"; g.fillText(s.label, x + 22, y);
      });
      if (more) { g.fillStyle = "#66707a"; g.fillText("…", lx + 26, ly + 9 + 14 * shown.length); }
    }
    canvas.dataset.points = String(points);
    canvas.dataset.marked = String(marked);
  }

  global.Plot = {draw: draw, palette: PALETTE};
})(window);
