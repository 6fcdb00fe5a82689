// Constraints (restricted volumes) and the audit log: the list the server serves (GET /v1/airspace
// first, then the operator stream's "constraints" whenever it changes), drawn in the scene and
// listed with a delete button per row; a form that creates one from an ENU box (typed, or its
// ground corners clicked in the scene); and the audit panel (GET /v1/audit), refreshed every few
// seconds and after each change made here. A server that knows no constraints (no "constraints" in
// /v1/airspace) gets neither panel and no request for them.

import { getJson, sendJson } from "./api.js";

const AUDIT_EVERY_MS = 3000;
const AUDIT_COUNT = 50;
const CONFIRM_MS = 4000;

const $ = (id) => document.getElementById(id);

/** An RFC 3339 time as the panels show it: UTC, the date only when it is not today. */
export function when(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  const s = d.toISOString();
  const today = new Date().toISOString().slice(0, 10);
  return (s.slice(0, 10) === today ? "" : s.slice(0, 10) + " ") + s.slice(11, 19) + "Z";
}

/** What the list says of a constraint's time: active (until when), or from when. */
export function status(c) {
  if (c.active) return "active" + (c.end ? " until " + when(c.end) : "");
  return "from " + when(c.start) + (c.end ? " to " + when(c.end) : "");
}

/** What an audit entry's detail says, in a line: how many UAVs a command took, a priority and
 * what it was, an emergency declared or over, and the reason given. */
export function detailOf(entry) {
  const d = entry.detail || {};
  const action = entry.action || "";
  const parts = [];
  if (action.startsWith("command.") && Array.isArray(d.uavs)) {
    const n = d.uavs.length; // (the log keeps the first 1,000)
    parts.push(`${n >= 1000 ? "1,000 or more" : n} UAV${n === 1 ? "" : "s"}`);
  } else if (action === "uav.priority") {
    parts.push(`priority ${d.priority}` + (d.was === undefined ? "" : ` (was ${d.was})`));
  } else if (action === "uav.emergency") {
    parts.push("emergency declared");
  } else if (action === "uav.emergency_end") {
    parts.push("emergency over");
  }
  if (d.reason) parts.push(`“${d.reason}”`);
  return parts.join(" · ");
}

/** A datetime-local input's value (read as UTC) as RFC 3339, or null when empty. */
const utc = (value) => (value ? value + (value.length === 16 ? ":00" : "") + "Z" : null);

function el(tag, props = {}, ...children) {
  const e = document.createElement(tag);
  Object.assign(e, props);
  e.append(...children);
  return e;
}

export class Constraints {
  constructor(scene, audit) {
    this.scene = scene;
    this.audit = audit;
    this.supported = false; // the server serves constraints (its /v1/airspace lists them)
    this.list = [];
    this.confirming = new Map(); // id → timer of a delete button waiting for its second click
    this.picking = 0; // 0: not picking; 1: the first ground corner next; 2: the second
    this.corner = null;
    this.groundZ = 0;
    this.topZ = 0;
    const form = $("constraint-form");
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      this.create();
    });
    form.addEventListener("input", () => this.preview());
    $("constraint-pick").addEventListener("click", () =>
      this.picking ? this.stopPicking() : this.startPicking(),
    );
    window.addEventListener("keydown", (e) => e.key === "Escape" && this.picking && this.stopPicking());
  }

  /** The world's floor and ceiling (z), for a picked box's default band. */
  setMap(map) {
    this.groundZ = map.min[2];
    this.topZ = map.max[2];
  }

  /** The current list (undefined: a server without constraints). */
  load(list) {
    if (list === undefined) {
      if (!this.supported) this.show(false);
      return;
    }
    if (!this.supported) this.show(true);
    this.list = list;
    this.scene.setConstraints(list);
    this.render();
  }

  show(on) {
    this.supported = on;
    $("constraints").hidden = !on;
    if (!on) {
      this.list = [];
      this.scene.setConstraints([]);
      this.stopPicking();
    }
  }

  render() {
    const rows = this.list.map((c) => {
      const del = el("button", { type: "button", className: "delete", textContent: "Delete" });
      del.dataset.id = c.id;
      if (this.confirming.has(c.id)) this.armed(del);
      del.addEventListener("click", () => this.remove(c.id, del));
      const head = el(
        "div",
        { className: "row" },
        el("b", { className: "id", textContent: c.id }),
        el("span", { className: "status", textContent: status(c) }),
        del,
      );
      const meta = el("div", {
        className: "meta",
        textContent: `${c.created_by} · ${c.cells} cells · z ${c.enu.z[0]}–${c.enu.z[1]} m`,
        title: `created ${when(c.created_at)} by ${c.created_by}`,
      });
      const li = el("li", {}, head, el("div", { className: "reason", textContent: c.reason }), meta);
      li.dataset.id = c.id;
      li.dataset.active = c.active;
      return li;
    });
    $("constraint-list").replaceChildren(...rows);
    $("constraint-count").textContent = this.list.length ? String(this.list.length) : "";
    $("constraint-empty").hidden = this.list.length > 0;
  }

  armed(button) {
    button.textContent = "Confirm delete";
    button.classList.add("armed");
  }

  /** Delete on the second click (within a few seconds) of a row's button. */
  async remove(id, button) {
    if (!this.confirming.has(id)) {
      this.armed(button);
      this.confirming.set(
        id,
        setTimeout(() => {
          this.confirming.delete(id);
          this.render();
        }, CONFIRM_MS),
      );
      return;
    }
    clearTimeout(this.confirming.get(id));
    this.confirming.delete(id);
    button.disabled = true;
    try {
      await sendJson("DELETE", `v1/constraints/${encodeURIComponent(id)}`);
      this.note(`deleted ${id}`, "ok");
      this.load(this.list.filter((c) => c.id !== id)); // the stream says so too, a tick later
    } catch (e) {
      this.note(e.message, "error");
      button.disabled = false;
      this.render();
    }
    this.audit.refresh();
  }

  /** The form's box as [min, max], or null while a corner is incomplete or empty. */
  box() {
    const v = (name) => {
      const raw = $(`constraint-${name}`).value;
      return raw === "" ? NaN : Number(raw);
    };
    const lo = ["min-x", "min-y", "min-z"].map(v);
    const hi = ["max-x", "max-y", "max-z"].map(v);
    if (![...lo, ...hi].every(Number.isFinite)) return null;
    return [lo, hi];
  }

  preview() {
    const b = this.box();
    this.scene.setPreview(b && b[0].every((x, k) => x < b[1][k]) ? b : null);
  }

  async create() {
    const box = this.box();
    if (!box) {
      this.note("give both corners of the box (x, y, z)", "error");
      return;
    }
    const body = {
      id: $("constraint-id").value.trim(),
      reason: $("constraint-reason").value.trim(),
      volume: { box: { min: box[0], max: box[1] } },
    };
    const start = utc($("constraint-start").value);
    const end = utc($("constraint-end").value);
    if (start) body.start = start;
    if (end) body.end = end;
    const submit = $("constraint-form").querySelector("button[type=submit]");
    submit.disabled = true;
    try {
      const c = await sendJson("POST", "v1/constraints", body);
      this.note(`created ${c.id} (${c.cells} cells, ${status(c)})`, "ok");
      if (!this.list.some((x) => x.id === c.id)) this.load([...this.list, c]);
      for (const name of ["id", "reason", "min-x", "min-y", "max-x", "max-y", "start", "end"]) {
        $(`constraint-${name}`).value = "";
      }
      $("constraint-pick-hint").textContent = "";
      this.preview();
    } catch (e) {
      this.note(e.message, "error");
    } finally {
      submit.disabled = false;
    }
    this.audit.refresh();
  }

  /** What the last create or delete came to: the server's refusal in full. */
  note(text, kind) {
    const n = $("constraint-error");
    n.textContent = text;
    n.dataset.kind = kind;
    n.hidden = !text;
  }

  startPicking() {
    this.picking = 1;
    this.corner = null;
    document.body.dataset.picking = "1";
    $("constraint-pick").textContent = "Cancel picking";
    $("constraint-pick-hint").textContent = "click the box's first ground corner in the scene";
  }

  stopPicking() {
    this.picking = 0;
    delete document.body.dataset.picking;
    $("constraint-pick").textContent = "Pick on map";
    $("constraint-pick-hint").textContent = "";
  }

  /** A click on the ground (ENU, or null off it) while picking: the first corner, then the other. */
  pick(point) {
    if (!point) {
      $("constraint-pick-hint").textContent = "that is not the ground: click inside the map";
      return;
    }
    const at = [Math.round(point.x * 10) / 10, Math.round(point.y * 10) / 10];
    if (this.picking === 1) {
      this.corner = at;
      this.picking = 2;
      $("constraint-pick-hint").textContent = `first corner (${at.join(", ")}); now click the opposite one`;
      return;
    }
    const [a, b] = [this.corner, at];
    $("constraint-min-x").value = Math.min(a[0], b[0]);
    $("constraint-min-y").value = Math.min(a[1], b[1]);
    $("constraint-max-x").value = Math.max(a[0], b[0]);
    $("constraint-max-y").value = Math.max(a[1], b[1]);
    if ($("constraint-min-z").value === "") $("constraint-min-z").value = this.groundZ;
    if ($("constraint-max-z").value === "") $("constraint-max-z").value = this.topZ;
    this.stopPicking();
    $("constraint-pick-hint").textContent = "corners set: check the z band, then Create";
    this.preview();
  }
}

/** The audit log (newest first), polled while the page is connected to a server that keeps one. */
export class Audit {
  constructor() {
    this.timer = 0;
    this.busy = false;
    this.again = false;
    this.on = false; // polled: connected to a server that keeps a log this token may read
    this.entries = [];
  }

  start() {
    this.stop();
    this.on = true;
    $("audit").hidden = false;
    this.refresh();
    this.timer = setInterval(() => document.visibilityState === "visible" && this.refresh(), AUDIT_EVERY_MS);
  }

  stop() {
    this.on = false;
    clearInterval(this.timer);
    this.timer = 0;
  }

  hide() {
    this.stop();
    $("audit").hidden = true;
  }

  async refresh() {
    if (!this.on) return;
    if (this.busy) {
      this.again = true; // one more as soon as this one is back: it may predate a change
      return;
    }
    this.busy = true;
    try {
      const body = await getJson(`v1/audit?count=${AUDIT_COUNT}`);
      this.entries = body.entries;
      this.render();
      this.say("");
    } catch (e) {
      if (e.status === 403 || e.status === 404) {
        this.stop(); // this token may not read it, or this server keeps none: asking again would not help
        this.say(
          e.status === 403 ? "this token cannot read the audit log" : "this server keeps no audit log",
        );
      } else {
        this.say(e.message);
      }
    } finally {
      this.busy = false;
    }
    if (this.again) {
      this.again = false;
      this.refresh();
    }
  }

  say(text) {
    $("audit-note").textContent = text;
    $("audit-note").hidden = !text;
  }

  render() {
    // each entry a row (at, by, action, target), and under it, across the last three columns,
    // what its detail says (a command's count of UAVs, a priority, the reason) when it says anything
    const rows = this.entries.flatMap((e) => {
      const title = e.detail ? JSON.stringify(e.detail) : "";
      const tr = el(
        "tr",
        { title },
        el("td", { textContent: when(e.at).replace(/Z$/, ""), title: e.at }),
        el("td", { textContent: e.by, title: e.by }),
        el("td", { textContent: e.action }),
        el("td", { className: "target", textContent: (e.target ?? "").replaceAll(",", ", ") }),
      );
      tr.dataset.action = e.action;
      tr.dataset.target = e.target ?? "";
      const said = detailOf(e);
      if (!said) return [tr];
      tr.classList.add("has-detail");
      const more = el(
        "tr",
        { className: "detail", title },
        el("td"),
        el("td", { colSpan: 3, textContent: said }),
      );
      more.dataset.of = e.action;
      return [tr, more];
    });
    $("audit-rows").replaceChildren(...rows);
    $("audit").dataset.entries = this.entries.length;
    $("audit-empty").hidden = this.entries.length > 0;
  }
}
