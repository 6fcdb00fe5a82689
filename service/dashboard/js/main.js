// The dashboard page: sign in with a token, draw the live airspace from the operator stream, the
// stats and their plot, a clicked UAV's details, operators' controls (hold, land, resume; a UAV's
// priority and emergency), constraints (drawn, listed, created and deleted) with the audit log,
// and replays of trajectory files.
// `window.pharos` exposes the scene and the fleet to the browser console and to the tests.

import { OperatorSocket, get, getJson, token } from "./api.js";
import { Fleet, STATES } from "./fleet.js";
import { Plot } from "./plot.js";
import { Audit, Constraints } from "./constraints.js";
import { Controls } from "./controls.js";
import { ACTION_NAMES, Player, parseTrajectory, stepView } from "./replay.js";
import {
  AirspaceScene,
  CONSTRAINT_COLOURS,
  EMERGENCY_COLOUR,
  HUMAN_COLOUR,
  LEASE_COLOURS,
  UAV_COLOURS,
} from "./scene.js";

const $ = (id) => document.getElementById(id);
const sceneEl = $("scene");
const scene = new AirspaceScene(sceneEl);
const fleet = new Fleet();
const audit = new Audit();
const constraints = new Constraints(scene, audit);
const controls = new Controls(
  audit,
  () => {
    scene.setEmergencies(replay ? [] : controls.emergencies());
    showSelection();
  },
  (id) => select(id),
);
const plot = new Plot($("plot"), [
  { key: "uavs", label: "UAVs", colour: "#22d3ee", digits: 0 },
  { key: "tick_ms", label: "tick latency (ms)", colour: "#a78bfa", digits: 1 },
  { key: "human_fear", label: "h.f. (human fear)", colour: "#f472b6", digits: 4 },
  { key: "spatial_entropy", label: "spatial entropy", colour: "#fbbf24", digits: 3 },
  { key: "conflicts", label: "conflicts", colour: "#ff1f3d", digits: 0 },
]);

let socket = null;
let map = null;
let replay = null; // {name, header, steps, player, view} while replaying
let selectedId = null;
let plotDirty = false; // points arrived since the plot was last drawn

// --- messages and connection state ------------------------------------------------------------

function say(text, kind = "error") {
  const el = $("message");
  el.hidden = !text;
  el.textContent = text || "";
  el.dataset.kind = kind;
}

function connection(state, text) {
  const el = $("connection");
  el.dataset.state = state;
  el.textContent = text;
}

function refused(error) {
  connection(error.status === 401 || error.status === 403 ? "refused" : "error", "not connected");
  say(error.message);
  if (error.status === 401 || error.status === 403) $("token").focus();
}

async function connect() {
  if (socket) socket.close();
  socket = null;
  audit.stop();
  controls.stop();
  connection("connecting", "connecting…");
  let airspace;
  try {
    map = await getJson("v1/airspace/map");
    const history = await getJson("v1/metrics/history");
    plot.seed(history);
    drawPlot();
    airspace = await getJson("v1/airspace");
  } catch (e) {
    refused(e);
    return;
  }
  say(null);
  scene.setMap(map);
  constraints.setMap(map);
  constraints.load(airspace.constraints); // absent: a server that knows none (no panels then)
  if (constraints.supported) audit.start();
  else audit.hide();
  controls.start(); // (hides itself on a server whose UAVs take no commands)
  if (replay) scene.fit(replay.min, replay.max);
  listReplays();
  socket = new OperatorSocket(onFrame, (state, text) => {
    connection(state, text);
    if (state === "refused") say(text);
  });
  socket.open();
}

// --- the live stream --------------------------------------------------------------------------

function onFrame(msg) {
  if (msg.constraints !== undefined) {
    // the whole list, on the ticks it changed (and in every snapshot)
    const was = constraints.supported;
    constraints.load(msg.constraints);
    if (!was) audit.start();
  }
  if (!fleet.apply(msg)) {
    socket?.resync(); // a frame was missed: the view waits for a snapshot
    return;
  }
  const m = msg.metrics;
  plot.push(m.tick, msg.time, m);
  plotDirty = true;
  showStats(m);
  sceneEl.dataset.tick = msg.tick;
  if (!replay) {
    const t0 = performance.now();
    scene.update(fleet.view(), selectedIndex());
    sceneEl.dataset.updateMs = (performance.now() - t0).toFixed(2);
    showSelection();
  }
}

function showStats(m) {
  const set = (id, text, value = text) => {
    const el = $(id);
    el.textContent = text;
    el.dataset.value = value;
  };
  $("tick").textContent = `tick ${m.tick}`;
  set("stat-uavs", String(m.uavs));
  set(
    "stat-tick-ms",
    `${m.tick_ms.toFixed(1)} ms (p50 ${m.tick_ms_p50.toFixed(1)}, p99 ${m.tick_ms_p99.toFixed(1)})` +
      ` + ${(m.fanout_ms ?? 0).toFixed(1)} ms fan-out`,
    m.tick_ms,
  );
  set("stat-hf", `${m.human_fear.toFixed(4)} (window mean ${m.human_fear_avg.toFixed(4)})`, m.human_fear);
  set(
    "stat-entropy",
    `${m.spatial_entropy.toFixed(3)} (normalised ${m.spatial_entropy_normalised.toFixed(3)}, ${m.window_ticks} ticks)`,
    m.spatial_entropy,
  );
  set("stat-conflicts", `${m.conflicts} now · ${m.conflicts_total} since start`, m.conflicts);
  $("stat-conflicts").classList.toggle("alarm", m.conflicts > 0);
  set("stat-humans", String(m.humans));
  const states = Object.entries(m.by_state).filter(([, n]) => n > 0);
  set("stat-states", states.map(([s, n]) => `${s} ${n}`).join(" · ") || "—", states.length);
  showZones(m.zones, m.instances);
}

// a zoned airspace (pharos serve --zone-size): its instances, and the zones nobody ticks now
function showZones(zones, instances) {
  for (const el of document.querySelectorAll(".zoned")) el.hidden = !zones;
  if (!zones) return;
  const held = Object.keys(instances ?? {}).length;
  const silent = Object.entries(zones.silent);
  const down = [
    ...zones.unowned.map((z) => `${z} (no owner)`),
    ...silent.map(([z, who]) => `${z} (${who} silent)`),
  ];
  const el = $("stat-zones");
  el.textContent =
    `${zones.count} zones of ${zones.metres} m on ${held} instance${held === 1 ? "" : "s"}` +
    (down.length ? ` · not ticking: ${down.join(", ")} (their UAVs hold their last leases)` : " · all ticking");
  el.dataset.value = String(down.length);
  el.classList.toggle("alarm", down.length > 0);
}

function drawPlot() {
  plot.draw();
  plotDirty = false;
}
setInterval(() => plotDirty && drawPlot(), 500);
$("plot-window").addEventListener("change", (e) => {
  plot.windowS = Number(e.target.value);
  drawPlot();
});
new ResizeObserver(drawPlot).observe($("plot"));

// --- selection --------------------------------------------------------------------------------

function selectedIndex() {
  if (selectedId === null) return -1;
  if (replay) return replay.view ? replay.view.ids.indexOf(selectedId) : -1;
  return fleet.index.get(selectedId) ?? -1;
}

const vec = (v, digits = 1) => (v ? `(${v.map((x) => x.toFixed(digits)).join(", ")})` : "—");

function showSelection() {
  const i = selectedIndex();
  $("selection").hidden = selectedId === null;
  if (selectedId === null) return;
  $("selection-id").textContent = selectedId;
  let fields;
  if (i < 0) {
    fields = [["", replay ? "not in this step" : "has left the airspace"]];
  } else if (replay) {
    const u = replay.steps[replay.player.index].uavs[i];
    fields = [
      ["Position", vec(u.position, 2)],
      ["Velocity", vec(u.velocity, 2) + " m/s"],
      ["Destination", vec(u.destination)],
      ["Action", ACTION_NAMES[u.action] ?? String(u.action)],
      ["Lease", `${vec(u.lease.min)} → ${vec(u.lease.max)}`],
      ["Arrived", (replay.steps[replay.player.index].arrivals ?? []).includes(u.id) ? "this step" : "no"],
    ];
  } else {
    const d = fleet.details(i);
    const lease = d.lease;
    fields = [
      ["State", d.state],
      ["Position", vec(d.position, 2)],
      ["Velocity", d.velocity ? vec(d.velocity, 2) + " m/s" : "—"],
      ["Destination", vec(d.destination)],
      ["Lease", lease ? `${lease.kind}, version ${lease.version}` : "none"],
      ["Lease min", lease ? vec(lease.min) : "—"],
      ["Lease max", lease ? vec(lease.max) : "—"],
      ["Telemetry age", d.telemetryAge === null ? "no telemetry yet" : `${d.telemetryAge.toFixed(2)} s`],
      ["Violations", String(d.violations)],
      ...controls.fields(selectedId),
    ];
  }
  $("selection-fields").replaceChildren(
    ...fields.flatMap(([k, v]) => {
      const dt = document.createElement("dt");
      const dd = document.createElement("dd");
      dt.textContent = k;
      dd.textContent = v;
      return [dt, dd];
    }),
  );
}

function select(id) {
  selectedId = id;
  scene.highlight(selectedIndex());
  controls.showFor(replay ? null : id);
  showSelection();
}

let down = null;
sceneEl.addEventListener("pointerdown", (e) => {
  down = e.button === 0 ? [e.clientX, e.clientY] : null;
});
sceneEl.addEventListener("pointerup", (e) => {
  if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 5) return; // a drag: orbit
  if (constraints.picking) {
    constraints.pick(scene.groundAt(e.clientX, e.clientY)); // a corner of a new constraint's box
    return;
  }
  const i = scene.pick(e.clientX, e.clientY);
  const id = i >= 0 ? scene.view.ids[i] : null;
  const add = e.shiftKey || e.ctrlKey || e.metaKey;
  if (!replay) controls.pick(id, add); // shift/ctrl-click adds a UAV to the selection (or drops it)
  if (id !== null || !add) select(id);
});

// --- replay -----------------------------------------------------------------------------------

async function listReplays() {
  let list = [];
  try {
    list = await getJson("v1/replays");
  } catch {
    // a server without replays to offer (or an older one): the file picker still works
  }
  $("replay-list").replaceChildren(
    ...list.map((r) => {
      const option = document.createElement("option");
      option.value = r.url;
      option.dataset.name = r.name;
      option.textContent = `${r.name} (${r.bytes === null ? "missing" : size(r.bytes)})`;
      option.disabled = r.bytes === null;
      return option;
    }),
  );
  $("replay-server").hidden = list.length === 0;
}

const size = (bytes) => (bytes < 1e6 ? `${Math.ceil(bytes / 1e3)} kB` : `${(bytes / 1e6).toFixed(1)} MB`);

function startReplay(text, name) {
  let parsed;
  try {
    parsed = parseTrajectory(text);
  } catch (e) {
    say(`${name}: not a replayable trajectory — ${e.message}`);
    return;
  }
  say(null);
  if (replay) replay.player.pause();
  replay = { name, ...parsed, view: null };
  replay.player = new Player(parsed.steps.length, showStep);
  replay.player.speed = Number($("replay-speed").value);
  document.body.dataset.mode = "replay";
  scene.showConstraints(false); // the live airspace's, not the replay's
  scene.setEmergencies([]);
  controls.showFor(null);
  $("replay-controls").hidden = false;
  $("replay-slider").max = String(parsed.steps.length - 1);
  const h = parsed.header;
  $("replay-info").textContent =
    `${name}: ${h.controller} on ${h.scenario || "an unnamed scenario"}` +
    `${h.model ? ` (${h.model})` : ""} · ${parsed.steps.length} steps`;
  if (!map) scene.setBounds(parsed.min, parsed.max);
  scene.fit(parsed.min, parsed.max);
  replay.player.seek(0);
}

function showStep(index) {
  const step = replay.steps[index];
  const t0 = performance.now();
  replay.view = stepView(step, replay.view);
  scene.update(replay.view, selectedIndex());
  sceneEl.dataset.updateMs = (performance.now() - t0).toFixed(2);
  const n = replay.steps.length;
  const el = $("replay");
  const state = replay.player.playing ? "playing" : index === n - 1 ? "ended" : "paused";
  Object.assign(el.dataset, { step: index, steps: n, state });
  $("replay-slider").value = String(index);
  $("replay-play").textContent = replay.player.playing ? "Pause" : "Play";
  $("replay-label").textContent =
    `step ${index + 1}/${n} · t ${step.t} · ${step.uavs.length} UAVs · ` +
    `${sceneEl.dataset.conflictLeases} overlapping leases`;
  showSelection();
}

function stopReplay() {
  if (!replay) return;
  replay.player.pause();
  replay = null;
  document.body.dataset.mode = "live";
  scene.showConstraints($("show-constraints").checked);
  scene.setEmergencies(controls.emergencies());
  controls.showFor(selectedId);
  $("replay-controls").hidden = true;
  $("replay").dataset.state = "none";
  if (map) scene.fit(map.min, map.max);
  scene.update(fleet.view(), selectedIndex());
  showSelection();
}

async function openFile(file) {
  try {
    startReplay(await file.text(), file.name);
  } catch (e) {
    say(`${file.name}: cannot be read (${e.message})`);
  }
}

$("replay-file").addEventListener("change", (e) => {
  if (e.target.files.length) openFile(e.target.files[0]);
  e.target.value = ""; // the same file again is a change too
});
$("replay-load").addEventListener("click", async () => {
  const picked = $("replay-list").selectedOptions[0];
  if (!picked) return;
  try {
    startReplay(await (await get(picked.value)).text(), picked.dataset.name);
  } catch (e) {
    say(e.message);
  }
});
$("replay-play").addEventListener("click", () => {
  if (!replay) return;
  if (replay.player.playing) replay.player.pause();
  else replay.player.play();
  showStep(replay.player.index);
});
$("replay-speed").addEventListener("change", (e) => {
  if (replay) replay.player.speed = Number(e.target.value);
});
$("replay-slider").addEventListener("input", (e) => replay && replay.player.seek(Number(e.target.value)));
$("replay-exit").addEventListener("click", stopReplay);

let dragDepth = 0; // dragenter/leave fire for every child element crossed
window.addEventListener("dragenter", (e) => {
  if (!e.dataTransfer.types.includes("Files")) return;
  e.preventDefault();
  dragDepth++;
  $("drop").hidden = false;
});
window.addEventListener("dragover", (e) => e.preventDefault());
window.addEventListener("dragleave", () => {
  dragDepth = Math.max(0, dragDepth - 1);
  if (!dragDepth) $("drop").hidden = true;
});
window.addEventListener("drop", (e) => {
  e.preventDefault();
  dragDepth = 0;
  $("drop").hidden = true;
  if (e.dataTransfer.files.length) openFile(e.dataTransfer.files[0]);
});

// --- token, legend, start ---------------------------------------------------------------------

$("auth").addEventListener("submit", (e) => {
  e.preventDefault();
  token.set($("token").value.trim());
  connect();
});
$("forget").addEventListener("click", () => {
  token.set("");
  $("token").value = "";
  if (socket) socket.close();
  socket = null;
  audit.stop();
  controls.stop();
  connection("idle", "not connected");
});
$("show-buildings").addEventListener("change", (e) => scene.showBuildings(e.target.checked));
$("show-constraints").addEventListener("change", (e) => scene.showConstraints(e.target.checked && !replay));
$("fit-view").addEventListener("click", () => scene.bounds && scene.fit(...scene.bounds));

$("legend").replaceChildren(
  ...[
    ...STATES.map((s, i) => [`UAV ${s}`, UAV_COLOURS[i], true]),
    ...["normal", "contingency", "conflict"].map((k, i) => [`${k} lease`, LEASE_COLOURS[i + 1], false]),
    ["UAV in emergency", EMERGENCY_COLOUR, "ring"],
    ["human", HUMAN_COLOUR, true],
    ["constraint, active", CONSTRAINT_COLOURS.active, false],
    ["constraint, not yet", CONSTRAINT_COLOURS.future, false],
  ].map(([label, colour, round]) => {
    const li = document.createElement("li");
    const swatch = document.createElement("span");
    if (round === "ring") {
      swatch.className = "swatch ring";
      swatch.style.borderColor = colour;
    } else {
      swatch.className = round ? "swatch round" : "swatch";
      swatch.style.background = colour;
    }
    li.dataset.label = label;
    li.append(swatch, label);
    return li;
  }),
);

window.pharos = {
  scene,
  fleet,
  plot,
  /** Client pixels of a UAV (by id) in what the scene shows now, or null. */
  screenOf: (id) => (scene.view ? scene.screenOf(scene.view.ids.indexOf(id)) : null),
  select,
  constraints,
  audit,
  controls,
  /** Client pixels of the top centre of a constraint (by id) as drawn, or null. */
  constraintScreen: (id) => scene.constraintScreen(id),
  /** Client pixels of an ENU point [x, y, z], or null. */
  screenAt: (point) => scene.toScreen(point),
  /** The ENU ground point under client pixels (what a corner pick takes), or null. */
  groundAt: (x, y) => scene.groundAt(x, y)?.toArray() ?? null,
};

$("token").value = token.get();
if (token.get()) connect();
else {
  // nothing is asked of the server before there is a token: a 401 would be the page's first words
  say(
    "Paste an operator or admin token above and press Connect (`pharos serve` writes its admin token " +
      "to .pharos/admin-token; with --insecure-no-auth any text will do).",
    "info",
  );
  $("token").focus();
}
