// The live airspace as the operator stream describes it: a snapshot, then per-tick diffs of the
// UAVs whose row changed since the frame each names. Kept columnar (one Float64Array of rows, slots swap-removed) so a tick of
// 1,000 UAVs is a few typed-array writes, and turned into the scene's `view` (see scene.js).

export const STATES = [
  "pending",
  "idle",
  "active",
  "arrived",
  "stale",
  "conflict",
  "held",
  "landing",
  "landed",
];
export const KINDS = ["none", "normal", "contingency", "conflict"];
const STATE_CODE = Object.fromEntries(STATES.map((s, i) => [s, i]));
const KIND_CODE = Object.fromEntries(KINDS.map((k, i) => [k, i]));

export class Fleet {
  constructor() {
    this.col = null; // column index of each name in the snapshot's uav_fields
    this.width = 0;
    this.reset();
  }

  reset() {
    this.n = 0;
    this.ids = [];
    this.index = new Map();
    this.rows = new Float64Array(0);
    this.rowTime = new Float64Array(0); // server time of the frame each row came with
    this.state = new Uint8Array(0);
    this.kind = new Uint8Array(0);
    this.humans = [];
    this.metrics = null;
    this.tick = -1;
    this.time = 0;
    this.receivedAt = 0;
  }

  /** Apply one stream message; false for a diff that does not follow the last frame applied
   * (its `after` is another tick: a frame was missed, or none came yet), which is left unapplied. */
  apply(msg) {
    if (msg.type === "snapshot") {
      this.col = Object.fromEntries(msg.uav_fields.map((f, i) => [f, i]));
      this.width = msg.uav_fields.length;
      this.reset();
    } else if (this.col === null || msg.after !== this.tick) {
      return false;
    }
    for (const id of msg.removed) this.remove(id);
    const u = msg.uavs;
    const w = this.width;
    for (let k = 0; k < u.id.length; k++) {
      let i = this.index.get(u.id[k]);
      if (i === undefined) i = this.add(u.id[k]);
      this.state[i] = STATE_CODE[u.state[k]] ?? 0;
      this.kind[i] = KIND_CODE[u.kind[k]] ?? 0;
      const row = u.rows[k];
      for (let f = 0; f < w; f++) this.rows[i * w + f] = row[f] ?? NaN;
      this.rowTime[i] = msg.time;
    }
    this.humans = msg.humans;
    this.metrics = msg.metrics;
    this.tick = msg.tick;
    this.time = msg.time;
    this.receivedAt = performance.now();
    return true;
  }

  add(id) {
    if (this.n === this.state.length) this.grow(Math.max(64, 2 * this.n));
    const i = this.n++;
    this.ids[i] = id;
    this.index.set(id, i);
    return i;
  }

  remove(id) {
    const i = this.index.get(id);
    if (i === undefined) return;
    const last = --this.n;
    const w = this.width;
    if (i !== last) {
      this.ids[i] = this.ids[last];
      this.index.set(this.ids[i], i);
      this.rows.copyWithin(i * w, last * w, (last + 1) * w);
      this.rowTime[i] = this.rowTime[last];
      this.state[i] = this.state[last];
      this.kind[i] = this.kind[last];
    }
    this.ids.length = last;
    this.index.delete(id);
  }

  grow(cap) {
    const rows = new Float64Array(cap * this.width);
    rows.set(this.rows.subarray(0, this.n * this.width));
    this.rows = rows;
    for (const name of ["rowTime", "state", "kind"]) {
      const bigger = new this[name].constructor(cap);
      bigger.set(this[name].subarray(0, this.n));
      this[name] = bigger;
    }
  }

  /** The scene's view of the fleet now (typed arrays reused between ticks). */
  view() {
    const n = this.n;
    const v = (this._view = ensureView(this._view, n, this.humans.length));
    v.ids = this.ids;
    if (this.col === null) return v; // no snapshot yet: nothing
    const { rows, width: w, col } = this;
    const groups = [
      [v.pos, col.x, col.y, col.z],
      [v.dest, col.dest_x, col.dest_y, col.dest_z],
      [v.lmin, col.min_x, col.min_y, col.min_z],
      [v.lmax, col.max_x, col.max_y, col.max_z],
    ];
    for (let i = 0; i < n; i++) {
      const r = i * w;
      for (const [out, a, b, c] of groups) {
        out[3 * i] = rows[r + a];
        out[3 * i + 1] = rows[r + b];
        out[3 * i + 2] = rows[r + c];
      }
      v.look[i] = this.state[i];
      v.leaseLook[i] = Number.isNaN(v.lmin[3 * i]) ? 0 : this.kind[i];
    }
    this.humans.forEach((h, j) => {
      v.humans[2 * j] = h[1];
      v.humans[2 * j + 1] = h[2];
    });
    return v;
  }

  /** Everything the panel shows about UAV `i`; its telemetry age counted on to this moment. */
  details(i) {
    const r = i * this.width;
    const c = this.col;
    const at = (name) => this.rows[r + c[name]];
    const vec = (a, b, d) => (Number.isNaN(at(a)) ? null : [at(a), at(b), at(d)]);
    const since = this.time - this.rowTime[i] + (performance.now() - this.receivedAt) / 1000;
    const age = at("telemetry_age");
    return {
      id: this.ids[i],
      state: STATES[this.state[i]],
      position: vec("x", "y", "z"),
      velocity: vec("vx", "vy", "vz"),
      destination: vec("dest_x", "dest_y", "dest_z"),
      lease: Number.isNaN(at("min_x"))
        ? null
        : {
            kind: KINDS[this.kind[i]],
            min: vec("min_x", "min_y", "min_z"),
            max: vec("max_x", "max_y", "max_z"),
            version: at("version"),
          },
      telemetryAge: Number.isNaN(age) ? null : age + since,
      violations: at("violations"),
    };
  }
}

/** A view with room for `n` UAVs and `h` humans (the previous one when it is big enough). */
export function ensureView(v, n, h) {
  if (!v || v.capacity < n) {
    const cap = Math.max(64, n, v ? 2 * v.capacity : 0);
    v = {
      capacity: cap,
      pos: new Float32Array(3 * cap),
      dest: new Float32Array(3 * cap),
      lmin: new Float32Array(3 * cap),
      lmax: new Float32Array(3 * cap),
      look: new Uint8Array(cap),
      leaseLook: new Uint8Array(cap),
      humans: new Float32Array(0),
      ids: [],
    };
  }
  if (v.humans.length < 2 * h) v.humans = new Float32Array(2 * h);
  v.n = n;
  v.h = h;
  return v;
}
