// The 3-D airspace: buildings, UAVs, humans, every lease and every constraint (a restricted
// volume), in the map's ENU metres (z up).
// One instanced mesh per kind of thing, so 1,000 UAVs and their leases are a handful of draw
// calls; instance buffers are written in place each tick and the scene renders only on change.
//
// A `view` (fleet.js, replay.js) is what one moment looks like: `n` UAVs with `ids`, and
// Float32Arrays `pos`, `dest`, `lmin`, `lmax` (3 per UAV, NaN where unknown), `look` (index in
// UAV_COLOURS) and `leaseLook` (0 no lease, 1 normal, 2 contingency, 3 conflict); `h` humans at
// `humans` (x, y pairs).

import {
  BoxGeometry,
  BufferAttribute,
  BufferGeometry,
  Color,
  CylinderGeometry,
  DirectionalLight,
  DynamicDrawUsage,
  GridHelper,
  HemisphereLight,
  InstancedBufferAttribute,
  InstancedMesh,
  LineBasicMaterial,
  LineSegments,
  Mesh,
  MeshBasicMaterial,
  MeshLambertMaterial,
  OrbitControls,
  PerspectiveCamera,
  PlaneGeometry,
  Scene,
  SphereGeometry,
  Vector3,
  WebGLRenderer,
} from "../vendor/three.module.min.js";

/** UAV colours in STATES order (fleet.js): pending, idle, active, arrived, stale, conflict, and an
 * operator's held, landing, landed. */
export const UAV_COLOURS = [
  "#94a3b8",
  "#e2e8f0",
  "#22d3ee",
  "#4ade80",
  "#fbbf24",
  "#ff1f3d",
  "#c084fc",
  "#a78bfa",
  "#7c3aed",
];
/** Lease colours by kind: (none), normal, contingency, conflict. */
export const LEASE_COLOURS = [null, "#38bdf8", "#f59e0b", "#ff1f3d"];
export const HUMAN_COLOUR = "#f472b6";
/** The pulsing marker (and the beacon up from the ground) of a UAV in an emergency. */
export const EMERGENCY_COLOUR = "#ff7a1a";
const PULSE_HZ = 1.25;
/** Constraint (restricted volume) colours: active now, and not yet (a future start). */
export const CONSTRAINT_COLOURS = { active: "#d946ef", future: "#818cf8" };
const DOUBLE_SIDE = 2; // three's DoubleSide (the bundle need not export a number)
const CONFLICT = 3;
const UAV_RADIUS = 0.7;
// the twelve edges of the unit cube as corner-index pairs (corner bits: x, y, z)
const EDGES = [0, 1, 2, 3, 4, 5, 6, 7, 0, 2, 1, 3, 4, 6, 5, 7, 0, 4, 1, 5, 2, 6, 3, 7];

const rgb = (hex) => new Color(hex).toArray();
const UAV_RGB = UAV_COLOURS.map(rgb);
const LEASE_RGB = LEASE_COLOURS.map((c) => (c ? rgb(c) : [0, 0, 0]));
const BUILDING_EDGE_RGB = rgb("#cbd5e1");

/** An instanced mesh that grows (by doubling) to whatever count it is asked to draw. */
class Instances {
  constructor(scene, geometry, material, renderOrder = 0) {
    Object.assign(this, {
      scene,
      geometry,
      material,
      renderOrder,
      mesh: null,
      capacity: 0,
    });
  }

  /** Room for `n` instances; returns the matrix and colour arrays to write. */
  reserve(n) {
    if (n > this.capacity || !this.mesh) {
      const visible = this.mesh ? this.mesh.visible : true;
      if (this.mesh) {
        this.scene.remove(this.mesh);
        this.mesh.dispose();
      }
      this.capacity = Math.max(64, n, 2 * this.capacity);
      const mesh = new InstancedMesh(this.geometry, this.material, this.capacity);
      mesh.instanceMatrix.setUsage(DynamicDrawUsage);
      mesh.instanceColor = new InstancedBufferAttribute(new Float32Array(3 * this.capacity), 3);
      mesh.instanceColor.setUsage(DynamicDrawUsage);
      mesh.frustumCulled = false; // the bounding sphere would be the one instance's
      mesh.renderOrder = this.renderOrder;
      mesh.visible = visible;
      this.scene.add(mesh);
      this.mesh = mesh;
    }
    return [this.mesh.instanceMatrix.array, this.mesh.instanceColor.array];
  }

  commit(count) {
    this.mesh.count = count;
    this.mesh.instanceMatrix.needsUpdate = true;
    this.mesh.instanceColor.needsUpdate = true;
  }
}

/** Column-major translate·scale matrix into `m` at instance `i`. */
function place(m, i, x, y, z, sx, sy, sz) {
  const o = 16 * i;
  m.fill(0, o, o + 16);
  m[o] = sx;
  m[o + 5] = sy;
  m[o + 10] = sz;
  m[o + 12] = x;
  m[o + 13] = y;
  m[o + 14] = z;
  m[o + 15] = 1;
}

function paint(c, i, [r, g, b]) {
  c[3 * i] = r;
  c[3 * i + 1] = g;
  c[3 * i + 2] = b;
}

/** Cuboid outlines (12 edges each) in one growable line buffer; with `beacon`, also a line from
 * the ground up to each cuboid, which finds a small conflict in a big map. */
class Outlines {
  constructor(scene, material, renderOrder = 0, beacon = false) {
    this.geometry = new BufferGeometry();
    this.lines = new LineSegments(this.geometry, material);
    this.lines.frustumCulled = false;
    this.lines.renderOrder = renderOrder;
    this.stride = 3 * (beacon ? 26 : 24); // floats per cuboid
    this.beacon = beacon;
    this.capacity = 0;
    scene.add(this.lines);
  }

  reserve(n) {
    if (n > this.capacity || this.capacity === 0) {
      this.capacity = Math.max(64, n, 2 * this.capacity);
      const size = this.stride * this.capacity;
      const pos = new BufferAttribute(new Float32Array(size), 3).setUsage(DynamicDrawUsage);
      const col = new BufferAttribute(new Float32Array(size), 3).setUsage(DynamicDrawUsage);
      this.geometry.setAttribute("position", pos);
      this.geometry.setAttribute("color", col);
    }
  }

  /** Outline `k`: the cuboid at offset `o` of `lo`/`hi` (3 floats each there). */
  write(k, lo, hi, o, [r, g, b]) {
    const p = this.geometry.attributes.position.array;
    const c = this.geometry.attributes.color.array;
    const at = this.stride * k;
    for (let e = 0; e < 24; e++) {
      const corner = EDGES[e];
      p[at + 3 * e] = corner & 1 ? hi[o] : lo[o];
      p[at + 3 * e + 1] = corner & 2 ? hi[o + 1] : lo[o + 1];
      p[at + 3 * e + 2] = corner & 4 ? hi[o + 2] : lo[o + 2];
    }
    if (this.beacon) {
      const x = (lo[o] + hi[o]) / 2;
      const y = (lo[o + 1] + hi[o + 1]) / 2;
      p.set([x, y, 0, x, y, lo[o + 2]], at + 72);
    }
    for (let v = at; v < at + this.stride; v += 3) {
      c[v] = r;
      c[v + 1] = g;
      c[v + 2] = b;
    }
  }

  commit(count) {
    this.geometry.setDrawRange(0, (this.stride / 3) * count);
    this.geometry.attributes.position.needsUpdate = true;
    this.geometry.attributes.color.needsUpdate = true;
  }
}

export class AirspaceScene {
  constructor(container) {
    this.container = container;
    // a CPU renderer (SwiftShader, llvmpipe: no GPU, or a VM) spends more on multisampling than
    // on everything else in this scene; it goes without
    const software = softwareGl();
    container.dataset.softwareGl = software;
    this.renderer = new WebGLRenderer({ antialias: !software });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    container.appendChild(this.renderer.domElement);
    this.scene = new Scene();
    this.scene.background = new Color("#0b1020");
    this.camera = new PerspectiveCamera(50, 1, 0.5, 5000);
    this.camera.up.set(0, 0, 1);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.enableDamping = true;
    this.controls.addEventListener("change", () => this.requestRender());
    this.scene.add(new HemisphereLight("#dbeafe", "#1e293b", 2.2));
    const sun = new DirectionalLight("#ffffff", 1.6);
    sun.position.set(-0.4, -0.6, 1);
    this.scene.add(sun);

    const lineMaterial = (opacity, extra = {}) =>
      new LineBasicMaterial({
        vertexColors: true,
        transparent: true,
        opacity,
        ...extra,
      });
    const basic = (colour, opacity, extra = {}) =>
      new MeshBasicMaterial({
        color: colour,
        transparent: true,
        opacity,
        depthWrite: false,
        ...extra,
      });
    this.uavs = new Instances(
      this.scene,
      new SphereGeometry(UAV_RADIUS, 14, 10),
      new MeshLambertMaterial({ color: "#ffffff" }),
    );
    const human = new CylinderGeometry(0.35, 0.35, 1.8, 10).rotateX(Math.PI / 2).translate(0, 0, 0.9);
    this.humans = new Instances(this.scene, human, new MeshLambertMaterial({ color: HUMAN_COLOUR }));
    const box = new BoxGeometry(1, 1, 1);
    this.buildings = new Instances(this.scene, box, new MeshLambertMaterial({ color: "#64748b" }));
    this.buildingEdges = new Outlines(this.scene, lineMaterial(0.35));
    this.leases = new Instances(this.scene, box, basic("#ffffff", 0.13), 1);
    // conflicts show through buildings and everything else, more opaque, drawn last
    this.conflicts = new Instances(this.scene, box, basic("#ffffff", 0.55, { depthTest: false }), 3);
    this.leaseEdges = new Outlines(this.scene, lineMaterial(0.55), 2);
    this.conflictEdges = new Outlines(this.scene, lineMaterial(1, { depthTest: false }), 4, true);

    const marker = basic("#ffffff", 0.9, { wireframe: true });
    this.selected = new Mesh(new SphereGeometry(UAV_RADIUS * 2.2, 16, 10), marker);
    const destMarker = basic("#4ade80", 0.9, { wireframe: true });
    this.selectedDest = new Mesh(new SphereGeometry(UAV_RADIUS * 1.2, 8, 6), destMarker);
    this.selectedLine = new LineSegments(
      new BufferGeometry().setAttribute("position", new BufferAttribute(new Float32Array(6), 3)),
      new LineBasicMaterial({
        color: "#4ade80",
        transparent: true,
        opacity: 0.8,
      }),
    );
    for (const m of [this.selected, this.selectedDest, this.selectedLine]) {
      m.visible = false;
      this.scene.add(m);
    }
    // emergencies: a wireframe ball round each, seen through everything, with a line down to the
    // ground (found in a big map), pulsing while there are any
    this.emergencyMaterial = basic(EMERGENCY_COLOUR, 0.9, { wireframe: true, depthTest: false });
    this.emergencyMarks = new Instances(
      this.scene,
      new SphereGeometry(UAV_RADIUS * 3, 12, 8),
      this.emergencyMaterial,
      5,
    );
    this.emergencyBeacons = new LineSegments(
      new BufferGeometry(),
      new LineBasicMaterial({ color: EMERGENCY_COLOUR, transparent: true, opacity: 0.9, depthTest: false }),
    );
    this.emergencyBeacons.frustumCulled = false;
    this.emergencyBeacons.renderOrder = 5;
    this.scene.add(this.emergencyBeacons);
    this.emergencyIds = new Set();
    this.emergencyCount = 0;
    setInterval(() => this.emergencyCount && this.requestRender(), 80); // the pulse
    this.constraintMeshes = []; // [{id, active, objects, anchor, label}]
    this.constraintsOn = true;
    this.preview = null; // the box the create form describes, drawn dashed
    this.ground = null;
    this.groundZ = 0;
    this.bounds = null; // [min, max] the camera was last fitted to
    this.view = null;
    this.frames = 0;
    this.pending = false;
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  resize() {
    const { clientWidth: w, clientHeight: h } = this.container;
    if (!w || !h) return;
    this.renderer.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  requestRender() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.controls.update(); // while damping: dispatches "change", which asks for the next frame
      if (this.emergencyCount) {
        const phase = 0.5 + 0.5 * Math.sin((performance.now() / 1000) * 2 * Math.PI * PULSE_HZ);
        this.emergencyMaterial.opacity = 0.3 + 0.7 * phase;
        this.emergencyBeacons.material.opacity = 0.4 + 0.6 * phase;
      }
      this.renderer.render(this.scene, this.camera);
      this.placeLabels();
      this.container.dataset.frames = ++this.frames;
    });
  }

  /** The ground and the buildings of a map (GET /v1/airspace/map), and the camera on it. */
  setMap(map) {
    const count = map.buildings.length;
    const [m, c] = this.buildings.reserve(count);
    this.buildingEdges.reserve(count);
    map.buildings.forEach((b, i) => {
      place(m, i, ...centreSize(b.min, b.max, 0));
      paint(c, i, [1, 1, 1]);
      this.buildingEdges.write(i, b.min, b.max, 0, BUILDING_EDGE_RGB);
    });
    this.buildings.commit(count);
    this.buildingEdges.commit(count);
    this.setBounds(map.min, map.max);
  }

  showBuildings(on) {
    this.buildings.mesh.visible = this.buildingEdges.lines.visible = on;
    this.requestRender();
  }

  /** A ground plate and grid under [min, max], and the camera looking at it all. */
  setBounds(min, max) {
    if (this.ground) this.scene.remove(...this.ground);
    const [dx, dy] = [max[0] - min[0], max[1] - min[1]];
    const [cx, cy] = [(min[0] + max[0]) / 2, (min[1] + max[1]) / 2];
    const plate = new Mesh(new PlaneGeometry(dx, dy), new MeshLambertMaterial({ color: "#111827" }));
    plate.position.set(cx, cy, min[2] - 0.02);
    const divisions = Math.max(1, Math.round(Math.max(dx, dy) / 10));
    const grid = new GridHelper(divisions * 10, divisions, "#334155", "#1f2937");
    grid.rotation.x = Math.PI / 2; // GridHelper lies in x-z; ours is the x-y ground
    grid.position.set(cx, cy, min[2] - 0.01);
    this.ground = [plate, grid];
    this.groundZ = min[2];
    this.scene.add(plate, grid);
    this.fit(min, max);
  }

  /** The camera south of [min, max] and above it, far enough back to see all of it. */
  fit(min, max) {
    this.bounds = [min, max];
    const centre = new Vector3().fromArray(min).add(new Vector3().fromArray(max)).multiplyScalar(0.5);
    const radius = Math.max(5, new Vector3().fromArray(max).sub(new Vector3().fromArray(min)).length() / 2);
    const distance = (0.9 * radius) / Math.tan(((this.camera.fov / 2) * Math.PI) / 180);
    this.controls.target.copy(centre);
    this.camera.position.copy(centre).addScaledVector(new Vector3(0.15, -0.75, 0.65).normalize(), distance);
    this.camera.far = 20 * (radius + distance);
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.requestRender();
  }

  /** Every constraint as a translucent prism: its `enu.outline` extruded over `enu.z`, coloured
   * by whether it is active yet, with a label (id and reason) over it. */
  setConstraints(list) {
    for (const c of this.constraintMeshes) {
      this.scene.remove(...c.objects);
      for (const o of c.objects) o.geometry.dispose();
      c.label.remove();
    }
    this.constraintMeshes = list.map((c) => {
      const colour = c.active ? CONSTRAINT_COLOURS.active : CONSTRAINT_COLOURS.future;
      const { objects, anchor } = prism(c.enu.outline, c.enu.z, colour, c.active ? 0.2 : 0.1);
      for (const o of objects) o.visible = this.constraintsOn;
      this.scene.add(...objects);
      const label = document.createElement("div");
      label.className = "constraint-label";
      label.dataset.id = c.id;
      label.dataset.active = c.active;
      const name = document.createElement("b");
      name.textContent = c.id;
      const reason = document.createElement("span");
      reason.textContent = c.reason;
      label.append(name, reason);
      label.title = `${c.id}: ${c.reason}${c.active ? "" : " (not active yet)"}`;
      label.hidden = !this.constraintsOn;
      this.container.appendChild(label);
      return { id: c.id, active: c.active, objects, anchor, label };
    });
    Object.assign(this.container.dataset, {
      constraints: list.length,
      activeConstraints: list.filter((c) => c.active).length,
    });
    this.requestRender();
  }

  showConstraints(on) {
    this.constraintsOn = on;
    for (const c of this.constraintMeshes) {
      for (const o of c.objects) o.visible = on;
      c.label.hidden = !on;
    }
    if (this.preview) for (const o of this.preview) o.visible = on;
    this.requestRender();
  }

  /** The box the create form describes ([min, max] ENU corners), or none (null). */
  setPreview(box) {
    if (this.preview) {
      this.scene.remove(...this.preview);
      for (const o of this.preview) o.geometry.dispose();
      this.preview = null;
    }
    if (box) {
      const [lo, hi] = box;
      const outline = [
        [lo[0], lo[1]],
        [hi[0], lo[1]],
        [hi[0], hi[1]],
        [lo[0], hi[1]],
      ];
      this.preview = prism(outline, [lo[2], hi[2]], "#fde047", 0.08).objects;
      for (const o of this.preview) o.visible = this.constraintsOn;
      this.scene.add(...this.preview);
    }
    this.requestRender();
  }

  /** Client pixels of a constraint's label anchor (the top of its centre), or null. */
  constraintScreen(id) {
    const c = this.constraintMeshes.find((m) => m.id === id);
    return c ? this.toScreen(c.anchor) : null;
  }

  /** Client pixels of an ENU point ([x, y, z] or a Vector3), or null when it is behind us. */
  toScreen(point) {
    if (Array.isArray(point)) point = new Vector3(...point);
    const p = point.clone().project(this.camera);
    if (p.z > 1 || p.z < -1) return null;
    const r = this.renderer.domElement.getBoundingClientRect();
    return {
      x: r.left + ((p.x + 1) / 2) * r.width,
      y: r.top + ((1 - p.y) / 2) * r.height,
    };
  }

  placeLabels() {
    if (!this.constraintMeshes.length) return;
    const box = this.container.getBoundingClientRect();
    for (const c of this.constraintMeshes) {
      const s = this.constraintsOn ? this.toScreen(c.anchor) : null;
      c.label.hidden = !s;
      if (!s) continue;
      c.label.style.left = `${s.x - box.left}px`;
      c.label.style.top = `${s.y - box.top}px`;
    }
  }

  /** The ENU point of the ground (z = the map's floor) under client pixels, or null (sky). */
  groundAt(clientX, clientY) {
    const r = this.renderer.domElement.getBoundingClientRect();
    const ndc = new Vector3(
      ((clientX - r.left) / r.width) * 2 - 1,
      1 - ((clientY - r.top) / r.height) * 2,
      0.5,
    );
    const dir = ndc.unproject(this.camera).sub(this.camera.position);
    if (Math.abs(dir.z) < 1e-9) return null;
    const t = (this.groundZ - this.camera.position.z) / dir.z;
    if (t <= 0) return null;
    return this.camera.position.clone().addScaledVector(dir, t);
  }

  /** Draw one moment (see the view format at the top); `selected` is a UAV index or -1. */
  update(view, selected = -1) {
    this.view = view;
    const n = view.n;
    const { pos, lmin, lmax, look, leaseLook } = view;
    const [um, uc] = this.uavs.reserve(n);
    const [lm, lc] = this.leases.reserve(n);
    this.leaseEdges.reserve(n);
    let leases = 0;
    let conflicts = 0;
    let visible = 0;
    for (let i = 0; i < n; i++) {
      const o = 3 * i;
      if (Number.isNaN(pos[o])) {
        place(um, i, 0, 0, 0, 0, 0, 0); // no telemetry yet: nowhere to draw it
      } else {
        place(um, i, pos[o], pos[o + 1], pos[o + 2], 1, 1, 1);
        visible++;
      }
      paint(uc, i, UAV_RGB[look[i]]);
      const kind = leaseLook[i];
      if (kind === 0 || kind === CONFLICT) continue;
      place(lm, leases, ...centreSize(lmin, lmax, o));
      paint(lc, leases, LEASE_RGB[kind]);
      this.leaseEdges.write(leases, lmin, lmax, o, LEASE_RGB[kind]);
      leases++;
    }
    this.uavs.commit(n);
    this.leases.commit(leases);
    this.leaseEdges.commit(leases);
    for (let i = 0; i < n; i++) if (leaseLook[i] === CONFLICT) conflicts++;
    const [cm, cc] = this.conflicts.reserve(conflicts);
    this.conflictEdges.reserve(conflicts);
    for (let i = 0, k = 0; i < n; i++) {
      if (leaseLook[i] !== CONFLICT) continue;
      place(cm, k, ...centreSize(lmin, lmax, 3 * i));
      paint(cc, k, LEASE_RGB[CONFLICT]);
      this.conflictEdges.write(k++, lmin, lmax, 3 * i, LEASE_RGB[CONFLICT]);
    }
    this.conflicts.commit(conflicts);
    this.conflictEdges.commit(conflicts);

    const [hm, hc] = this.humans.reserve(view.h);
    for (let j = 0; j < view.h; j++) {
      place(hm, j, view.humans[2 * j], view.humans[2 * j + 1], 0, 1, 1, 1);
      paint(hc, j, [1, 1, 1]);
    }
    this.humans.commit(view.h);
    this.drawEmergencies();
    this.highlight(selected);
    Object.assign(this.container.dataset, {
      uavs: n,
      visibleUavs: visible,
      leases: leases + conflicts,
      conflictLeases: conflicts,
      humans: view.h,
    });
    this.requestRender();
  }

  /** Mark the UAVs with these ids as in an emergency (an empty list: none). */
  setEmergencies(ids) {
    this.emergencyIds = new Set(ids);
    this.drawEmergencies();
    this.requestRender();
  }

  drawEmergencies() {
    const v = this.view;
    const marked = [];
    if (v && this.emergencyIds.size) {
      for (let i = 0; i < v.n; i++) {
        if (this.emergencyIds.has(v.ids[i]) && !Number.isNaN(v.pos[3 * i])) marked.push(i);
      }
    }
    const [m, c] = this.emergencyMarks.reserve(marked.length);
    const beacons = this.emergencyBeacons.geometry;
    let line = beacons.attributes.position;
    if (!line || line.count < 2 * marked.length) {
      const size = 6 * Math.max(16, 2 * marked.length);
      line = new BufferAttribute(new Float32Array(size), 3).setUsage(DynamicDrawUsage);
      beacons.setAttribute("position", line);
    }
    marked.forEach((i, k) => {
      const [x, y, z] = [v.pos[3 * i], v.pos[3 * i + 1], v.pos[3 * i + 2]];
      place(m, k, x, y, z, 1, 1, 1);
      paint(c, k, [1, 1, 1]);
      line.array.set([x, y, this.groundZ, x, y, z], 6 * k);
    });
    line.needsUpdate = true;
    beacons.setDrawRange(0, 2 * marked.length);
    this.emergencyMarks.commit(marked.length);
    this.emergencyCount = marked.length;
    this.container.dataset.emergencies = marked.length;
    this.container.dataset.emergencyIds = marked.map((i) => v.ids[i]).join(" ");
  }

  highlight(i) {
    const v = this.view;
    const on = v !== null && i >= 0 && i < v.n && !Number.isNaN(v.pos[3 * i]);
    this.selected.visible = on;
    const hasDest = on && !Number.isNaN(v.dest[3 * i]);
    this.selectedDest.visible = this.selectedLine.visible = hasDest;
    if (on) this.selected.position.fromArray(v.pos, 3 * i);
    if (hasDest) {
      this.selectedDest.position.fromArray(v.dest, 3 * i);
      const line = this.selectedLine.geometry.attributes.position;
      line.array.set(v.pos.subarray(3 * i, 3 * i + 3), 0);
      line.array.set(v.dest.subarray(3 * i, 3 * i + 3), 3);
      line.needsUpdate = true;
    }
    this.requestRender();
  }

  /** Where UAV `i` is on the page (client pixels), or null when it is not drawn or behind us. */
  screenOf(i) {
    const v = this.view;
    if (!v || i < 0 || i >= v.n || Number.isNaN(v.pos[3 * i])) return null;
    const p = new Vector3().fromArray(v.pos, 3 * i).project(this.camera);
    if (p.z > 1) return null;
    const r = this.renderer.domElement.getBoundingClientRect();
    return {
      x: r.left + ((p.x + 1) / 2) * r.width,
      y: r.top + ((1 - p.y) / 2) * r.height,
    };
  }

  /** The UAV drawn nearest to a click (within 16 px), or -1: screen-space, so small UAVs far
   * away are as easy to hit as near ones. */
  pick(clientX, clientY) {
    const v = this.view;
    if (!v) return -1;
    let best = -1;
    let bestD = 16 * 16;
    for (let i = 0; i < v.n; i++) {
      const s = this.screenOf(i);
      if (!s) continue;
      const d = (s.x - clientX) ** 2 + (s.y - clientY) ** 2;
      if (d < bestD) [best, bestD] = [i, d];
    }
    return best;
  }
}

/** A translucent prism over a ground `outline` ([[x, y], ...]) from `z[0]` to `z[1]`: its walls and
 * caps (one mesh, both faces drawn, seen through) and its edges; `anchor` is the top's centre. */
function prism(outline, [z0, z1], colour, opacity) {
  let ring = outline.map(([x, y]) => [x, y]);
  if (ring.length > 1 && ring[0][0] === ring.at(-1)[0] && ring[0][1] === ring.at(-1)[1]) ring.pop();
  if (signedArea(ring) < 0) ring.reverse();
  const n = ring.length;
  const pos = new Float32Array(6 * n); // bottom ring, then top ring
  ring.forEach(([x, y], i) => {
    pos.set([x, y, z0], 3 * i);
    pos.set([x, y, z1], 3 * (n + i));
  });
  const index = [];
  for (let i = 0; i < n; i++) {
    const j = (i + 1) % n;
    index.push(i, j, n + j, i, n + j, n + i);
  }
  for (const [a, b, c] of triangulate(ring)) index.push(a, c, b, n + a, n + b, n + c);
  const faces = new BufferGeometry().setAttribute("position", new BufferAttribute(pos, 3));
  faces.setIndex(index);
  const mesh = new Mesh(
    faces,
    new MeshBasicMaterial({
      color: colour,
      transparent: true,
      opacity,
      depthWrite: false,
      side: DOUBLE_SIDE,
    }),
  );
  mesh.renderOrder = 1;
  const edges = [];
  for (let i = 0; i < n; i++) {
    const j = (i + 1) % n;
    edges.push(i, j, n + i, n + j, i, n + i);
  }
  const lineGeometry = new BufferGeometry().setAttribute("position", new BufferAttribute(pos, 3));
  lineGeometry.setIndex(edges);
  // the edges show through buildings: a closure behind a tower is still there
  const lines = new LineSegments(
    lineGeometry,
    new LineBasicMaterial({
      color: colour,
      transparent: true,
      opacity: 0.85,
      depthTest: false,
    }),
  );
  lines.renderOrder = 4;
  const cx = ring.reduce((s, p) => s + p[0], 0) / n;
  const cy = ring.reduce((s, p) => s + p[1], 0) / n;
  return { objects: [mesh, lines], anchor: new Vector3(cx, cy, z1) };
}

function signedArea(ring) {
  let a = 0;
  for (let i = 0; i < ring.length; i++) {
    const [x0, y0] = ring[i];
    const [x1, y1] = ring[(i + 1) % ring.length];
    a += x0 * y1 - x1 * y0;
  }
  return a / 2;
}

/** Triangles (index triples, counter-clockwise) of a simple counter-clockwise polygon: ear
 * clipping, which a box or a hand-drawn polygon of a few dozen corners needs no better than. */
function triangulate(ring) {
  const left = ring.map((_, i) => i);
  const out = [];
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  let guard = 0;
  while (left.length > 3 && guard++ < 10000) {
    let clipped = false;
    for (let k = 0; k < left.length; k++) {
      const [ia, ib, ic] = [left[(k + left.length - 1) % left.length], left[k], left[(k + 1) % left.length]];
      const [a, b, c] = [ring[ia], ring[ib], ring[ic]];
      if (cross(a, b, c) <= 0) continue; // a reflex corner: no ear
      const inside = left.some(
        (j) =>
          j !== ia &&
          j !== ib &&
          j !== ic &&
          cross(a, b, ring[j]) >= 0 &&
          cross(b, c, ring[j]) >= 0 &&
          cross(c, a, ring[j]) >= 0,
      );
      if (inside) continue;
      out.push([ia, ib, ic]);
      left.splice(k, 1);
      clipped = true;
      break;
    }
    if (!clipped) break; // degenerate (collinear corners): what is left gets a fan
  }
  for (let k = 1; k + 1 < left.length; k++) out.push([left[0], left[k], left[k + 1]]);
  return out;
}

/** Whether WebGL here is drawn on the CPU (what a throwaway context says its renderer is). */
function softwareGl() {
  const gl = document.createElement("canvas").getContext("webgl2");
  if (!gl) return false;
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  gl.getExtension("WEBGL_lose_context")?.loseContext();
  return /swiftshader|llvmpipe|softpipe|software/i.test(name);
}

/** [cx, cy, cz, sx, sy, sz] of the cuboid at offset `o` of `lo`/`hi`. */
function centreSize(lo, hi, o) {
  return [
    (lo[o] + hi[o]) / 2,
    (lo[o + 1] + hi[o + 1]) / 2,
    (lo[o + 2] + hi[o + 2]) / 2,
    hi[o] - lo[o],
    hi[o + 1] - lo[o + 1],
    hi[o + 2] - lo[o + 2],
  ];
}
