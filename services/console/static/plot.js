// A small line plot on a canvas (the console runs offline: no chart library from a CDN).
// series: [{x: [], y: [], color, width, label}], opts: {band: [lo, hi], xlabel, ylabel, xmin, xmax, ymin, ymax}
function plotLines(canvas, series, opts = {}) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 48, R = 10, T = 10, B = 28;
  ctx.clearRect(0, 0, W, H);
  let xs = [], ys = [];
  for (const s of series) { xs = xs.concat(s.x); ys = ys.concat(s.y); }
  if (opts.band) ys = ys.concat(opts.band);
  let xmin = opts.xmin ?? Math.min(...xs), xmax = opts.xmax ?? Math.max(...xs);
  let ymin = opts.ymin ?? Math.min(...ys), ymax = opts.ymax ?? Math.max(...ys);
  if (!isFinite(xmin) || !isFinite(xmax)) { xmin = 0; xmax = 1; }
  if (!isFinite(ymin) || !isFinite(ymax)) { ymin = 0; ymax = 1; }
  if (xmax === xmin) xmax = xmin + 1;
  const pad = (ymax - ymin) * 0.08 || 1; ymin -= pad; ymax += pad;
  const px = x => L + (x - xmin) / (xmax - xmin) * (W - L - R);
  const py = y => H - B - (y - ymin) / (ymax - ymin) * (H - T - B);
  if (opts.band) {
    ctx.fillStyle = "rgba(46,125,50,0.12)";
    ctx.fillRect(L, py(opts.band[1]), W - L - R, py(opts.band[0]) - py(opts.band[1]));
    ctx.strokeStyle = "rgba(46,125,50,0.8)"; ctx.setLineDash([5, 4]); ctx.lineWidth = 1;
    for (const b of opts.band) { ctx.beginPath(); ctx.moveTo(L, py(b)); ctx.lineTo(W - R, py(b)); ctx.stroke(); }
    ctx.setLineDash([]);
  }
  ctx.strokeStyle = "#9aa3b2"; ctx.lineWidth = 1; ctx.beginPath();
  ctx.moveTo(L, T); ctx.lineTo(L, H - B); ctx.lineTo(W - R, H - B); ctx.stroke();
  ctx.fillStyle = "#6b7383"; ctx.font = "11px system-ui";
  for (let i = 0; i <= 4; i++) {
    const y = ymin + (ymax - ymin) * i / 4, x = xmin + (xmax - xmin) * i / 4;
    ctx.fillText(y.toFixed(Math.abs(ymax - ymin) < 5 ? 2 : 1), 2, py(y) + 4);
    const xr = Math.abs(xmax - xmin);
    ctx.fillText(x.toFixed(xr < 2 ? 2 : xr < 20 ? 1 : 0), px(x) - 10, H - B + 14);
  }
  if (opts.xlabel) ctx.fillText(opts.xlabel, W - R - 60, H - 2);
  if (opts.ylabel) ctx.fillText(opts.ylabel, L + 4, T + 10);
  for (const s of series) {
    if (!s.x.length) continue;
    ctx.strokeStyle = s.color || "#1d5fbf"; ctx.lineWidth = s.width || 1.5; ctx.beginPath();
    s.x.forEach((x, i) => { const X = px(x), Y = py(s.y[i]); i ? ctx.lineTo(X, Y) : ctx.moveTo(X, Y); });
    ctx.stroke();
  }
  let ly = T + 12;
  for (const s of series) if (s.label) {
    ctx.fillStyle = s.color || "#1d5fbf"; ctx.fillText(s.label, W - R - 150, ly); ly += 13;
  }
}
