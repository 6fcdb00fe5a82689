// Live metrics over the last minutes on one canvas, a strip per series: seeded from
// GET /v1/metrics/history (one entry per tick), then a point per operator-stream frame. Each
// strip draws the min–max of its points per pixel column, so 6,000 ticks cost 300 columns.

const KEEP_S = 600; // what the server's history holds

export class Plot {
  /** `series`: [{key, label, colour, digits}] drawn top to bottom. */
  constructor(canvas, series) {
    this.canvas = canvas;
    this.series = series;
    this.windowS = 300;
    this.clear();
  }

  clear() {
    this.t = [];
    this.v = Object.fromEntries(this.series.map((s) => [s.key, []]));
    this.lastTick = -Infinity;
    this.lastTime = -Infinity;
  }

  /** The history's columns; a missing column (e.g. spatial entropy) is a gap. */
  seed(history) {
    this.clear();
    history.tick.forEach((tick, i) => {
      const values = {};
      for (const { key } of this.series) values[key] = history[key]?.[i] ?? NaN;
      this.push(tick, history.time[i], values);
    });
  }

  push(tick, time, values) {
    if (tick === this.lastTick) return; // history and stream overlap by a tick
    if (tick < this.lastTick) {
      if (time <= this.lastTime) return;
      this.clear(); // ticks went back while time went on: the server restarted
    }
    this.lastTick = tick;
    this.lastTime = time;
    this.t.push(time);
    for (const { key } of this.series) this.v[key].push(values[key] ?? NaN);
    if (time - this.t[0] > KEEP_S * 1.1) {
      const drop = this.t.findIndex((x) => x >= time - KEEP_S);
      this.t.splice(0, drop);
      for (const { key } of this.series) this.v[key].splice(0, drop);
    }
  }

  draw() {
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(c.clientWidth * dpr);
    const h = Math.round(c.clientHeight * dpr);
    if (!w || !h) return;
    if (c.width !== w || c.height !== h) [c.width, c.height] = [w, h];
    const g = c.getContext("2d");
    g.clearRect(0, 0, w, h);
    const rows = this.series.length;
    const rowH = h / rows;
    const end = this.t.length ? this.t[this.t.length - 1] : 0;
    const start = end - this.windowS;
    const first = lowerBound(this.t, start);
    const cols = Math.max(1, Math.floor(w / dpr));
    g.font = `${11 * dpr}px system-ui, sans-serif`;
    g.textBaseline = "top";
    this.series.forEach((s, r) => {
      const top = r * rowH;
      const values = this.v[s.key];
      const lo = new Float64Array(cols).fill(Infinity);
      const hi = new Float64Array(cols).fill(-Infinity);
      let max = 0;
      for (let i = first; i < this.t.length; i++) {
        const y = values[i];
        if (Number.isNaN(y)) continue;
        const col = Math.min(cols - 1, Math.floor(((this.t[i] - start) / this.windowS) * cols));
        lo[col] = Math.min(lo[col], y);
        hi[col] = Math.max(hi[col], y);
        max = Math.max(max, y);
      }
      const scale = max > 0 ? max * 1.15 : 1;
      const yOf = (y) => top + rowH - 3 * dpr - (y / scale) * (rowH - 18 * dpr);
      g.strokeStyle = "#1f2937";
      g.beginPath();
      g.moveTo(0, top + rowH - 0.5);
      g.lineTo(w, top + rowH - 0.5);
      g.stroke();
      g.strokeStyle = s.colour;
      g.lineWidth = 1.5 * dpr;
      g.beginPath();
      let drawing = false;
      for (let k = 0; k < cols; k++) {
        if (lo[k] === Infinity) {
          drawing = false;
          continue;
        }
        const x = (k + 0.5) * dpr;
        if (drawing) g.lineTo(x, yOf(lo[k]));
        else g.moveTo(x, yOf(lo[k]));
        if (hi[k] !== lo[k]) g.lineTo(x, yOf(hi[k]));
        drawing = true;
      }
      g.stroke();
      const last = values.length ? values[values.length - 1] : NaN;
      g.fillStyle = "#94a3b8";
      g.fillText(s.label, 4 * dpr, top + 3 * dpr);
      g.fillStyle = s.colour;
      g.textAlign = "right";
      const text = Number.isNaN(last) ? "—" : last.toFixed(s.digits);
      g.fillText(`${text}  (max ${max.toFixed(s.digits)})`, w - 4 * dpr, top + 3 * dpr);
      g.textAlign = "left";
    });
  }
}

function lowerBound(a, x) {
  let [lo, hi] = [0, a.length];
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (a[mid] < x) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}
