// Replay of a `pharos.trajectory/1` file (evaluation/trajectory.py): a header line, then one JSON
// line per step with the UAVs' positions at its start and the lease that covered it. A step is
// the simulator's Δt (0.1 s) of flight; leases of one step that overlap are shown as conflicts.

import { ensureView } from "./fleet.js";

export const FORMAT = "pharos.trajectory/1";
export const ACTION_NAMES = ["hover", "+x", "-x", "+y", "-y", "+z", "-z"];
const STEP_MS = 100; // airspace/params.py: dt = 0.1
const LOOK_ACTIVE = 2;
const LOOK_ARRIVED = 3;
const LOOK_CONFLICT = 5;

/** {header, steps, min, max} of a trajectory file's text; throws an Error naming the bad line. */
export function parseTrajectory(text) {
  const lines = text.split("\n");
  let header;
  try {
    header = JSON.parse(lines[0]);
  } catch (e) {
    throw new Error(`line 1: not JSON (${e.message})`);
  }
  if (header?.format !== FORMAT) {
    throw new Error(`line 1: format ${JSON.stringify(header?.format ?? null)}, expected "${FORMAT}"`);
  }
  const steps = [];
  const min = [Infinity, Infinity, 0];
  const max = [-Infinity, -Infinity, 1];
  for (let k = 1; k < lines.length; k++) {
    if (!lines[k].trim()) continue;
    let step;
    try {
      step = JSON.parse(lines[k]);
    } catch (e) {
      throw new Error(`line ${k + 1}: not JSON (${e.message})`);
    }
    if (!Array.isArray(step?.uavs) || !Array.isArray(step.humans)) {
      throw new Error(`line ${k + 1}: a step needs "uavs" and "humans" lists`);
    }
    for (const u of step.uavs) {
      for (const p of [u.position, u.lease?.min, u.lease?.max]) {
        if (!Array.isArray(p) || p.length !== 3) {
          throw new Error(`line ${k + 1}: UAV ${JSON.stringify(u.id)} needs a position and lease {min, max}`);
        }
        for (let d = 0; d < 3; d++) {
          min[d] = Math.min(min[d], p[d]);
          max[d] = Math.max(max[d], p[d]);
        }
      }
    }
    steps.push(step);
  }
  if (!steps.length) throw new Error("no steps after the header");
  if (min[0] === Infinity) [min[0], min[1], max[0], max[1]] = [-10, -10, 10, 10];
  return { header, steps, min, max };
}

/** The scene's view of one step (into `v` when it has room); overlapping leases are conflicts. */
export function stepView(step, v) {
  const n = step.uavs.length;
  v = ensureView(v, n, step.humans.length);
  const arrived = new Set(step.arrivals ?? []);
  step.uavs.forEach((u, i) => {
    v.pos.set(u.position, 3 * i);
    if (Array.isArray(u.destination) && u.destination.length === 3) v.dest.set(u.destination, 3 * i);
    else v.dest.fill(NaN, 3 * i, 3 * i + 3);
    v.lmin.set(u.lease.min, 3 * i);
    v.lmax.set(u.lease.max, 3 * i);
    v.look[i] = arrived.has(u.id) ? LOOK_ARRIVED : LOOK_ACTIVE;
    v.leaseLook[i] = 1;
  });
  for (const i of overlapping(v.lmin, v.lmax, n)) {
    v.leaseLook[i] = 3;
    v.look[i] = LOOK_CONFLICT;
  }
  step.humans.forEach((h, j) => {
    v.humans[2 * j] = h.position[0];
    v.humans[2 * j + 1] = h.position[1];
  });
  v.ids = step.uavs.map((u) => u.id);
  return v;
}

/** Indices of the cuboids (3 floats each) that share interior with another: sweep along x. */
export function overlapping(lo, hi, n) {
  const order = Array.from({ length: n }, (_, i) => i).sort((a, b) => lo[3 * a] - lo[3 * b]);
  const hit = new Set();
  const eps = 1e-6;
  for (let a = 0; a < n; a++) {
    const i = order[a];
    for (let b = a + 1; b < n; b++) {
      const j = order[b];
      if (lo[3 * j] >= hi[3 * i] - eps) break;
      if (
        Math.min(hi[3 * i + 1], hi[3 * j + 1]) - Math.max(lo[3 * i + 1], lo[3 * j + 1]) > eps &&
        Math.min(hi[3 * i + 2], hi[3 * j + 2]) - Math.max(lo[3 * i + 2], lo[3 * j + 2]) > eps
      ) {
        hit.add(i);
        hit.add(j);
      }
    }
  }
  return hit;
}

/** Plays steps at `speed` × real time; `onStep(index)` on every change of step. */
export class Player {
  constructor(count, onStep) {
    Object.assign(this, {
      count,
      onStep,
      index: 0,
      speed: 1,
      playing: false,
      frame: 0,
      carry: 0,
      last: 0,
    });
  }

  play() {
    if (this.playing) return;
    if (this.index >= this.count - 1) this.seek(0);
    this.playing = true;
    this.carry = 0;
    this.last = performance.now();
    this.frame = requestAnimationFrame((t) => this.advance(t));
  }

  pause() {
    this.playing = false;
    cancelAnimationFrame(this.frame);
  }

  seek(index) {
    this.index = Math.max(0, Math.min(this.count - 1, index));
    this.onStep(this.index);
  }

  advance(now) {
    if (!this.playing) return;
    this.carry += (now - this.last) * this.speed;
    this.last = now;
    const steps = Math.floor(this.carry / STEP_MS);
    if (steps > 0) {
      this.carry -= steps * STEP_MS;
      const next = Math.min(this.count - 1, this.index + steps);
      this.playing = next < this.count - 1; // the last step ends the play
      this.seek(next);
      if (!this.playing) return;
    }
    this.frame = requestAnimationFrame((t) => this.advance(t));
  }
}
