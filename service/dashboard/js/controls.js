// Operators' controls: the UAVs a command is for (clicked in the scene, shift-click adds, or found
// by id), Hold / Land / Resume for them, or for all UAVs (a confirming second click), with an
// optional reason sent along; and for the UAV whose details show, its priority (PUT
// /v1/uavs/{id}/priority) and emergency (declared with a reason, ended). What the server knows of
// each UAV's priority, emergency and command comes from GET /v1/uavs, every few seconds and after
// each change made here; a refusal is shown in the server's own words.

import { getJson, sendJson } from "./api.js";

const POLL_MS = 2000;
const CONFIRM_MS = 6000;
const VERB = { hold: "Hold", land: "Land", resume: "Resume" };

const $ = (id) => document.getElementById(id);

function el(tag, props = {}, ...children) {
  const e = document.createElement(tag);
  Object.assign(e, props);
  e.append(...children);
  return e;
}

const plural = (n, one, many = one + "s") => `${n} ${n === 1 ? one : many}`;

export class Controls {
  /** `onChange()` after what is known of the UAVs changed; `onSelect(id)` shows a UAV's details. */
  constructor(audit, onChange, onSelect) {
    this.audit = audit;
    this.onChange = onChange;
    this.onSelect = onSelect;
    this.on = false; // polling: connected to a server whose UAVs take commands
    this.info = new Map(); // id → the UAV's view (state, priority, emergency, command)
    this.selection = new Set(); // the ids a command for "selected" goes to
    this.current = null; // the UAV whose details show
    this.armed = null; // {command, timer}: an "all" button waiting for its second click
    this.timer = 0;
    this.busy = false;
    this.again = false;
    this.listed = null; // the ids the find field's list offers, one a line

    $("controls-find-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.find($("controls-find").value);
    });
    $("controls-clear").addEventListener("click", () => this.setSelection([]));
    for (const command of Object.keys(VERB)) {
      $(`controls-${command}`).addEventListener("click", () => this.commandSelected(command));
      $(`controls-${command}-all`).addEventListener("click", () => this.commandAll(command));
    }
    $("uav-priority-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.setPriority();
    });
    $("uav-emergency-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.declare();
    });
    $("uav-emergency-end").addEventListener("click", () => this.endEmergency());
    this.render();
  }

  // --- what the server knows ------------------------------------------------------------------

  start() {
    this.stop();
    this.on = true;
    this.refresh();
    this.timer = setInterval(() => document.visibilityState === "visible" && this.refresh(), POLL_MS);
  }

  stop() {
    this.on = false;
    clearInterval(this.timer);
    this.timer = 0;
  }

  hide() {
    this.stop();
    $("controls").hidden = true;
    $("uav-controls").hidden = true;
  }

  async refresh() {
    if (!this.on) return;
    if (this.busy) {
      this.again = true; // one more when this one is back: it may predate a change
      return;
    }
    this.busy = true;
    try {
      const list = await getJson("v1/uavs");
      if (list.length && !("command" in list[0])) {
        this.hide(); // a server without operator controls
        this.note("");
        return;
      }
      this.info = new Map(list.map((u) => [u.id, u]));
      $("controls").hidden = false;
      this.render();
      this.showFor(this.current);
      this.onChange();
    } catch (e) {
      if (e.status === 401 || e.status === 403) {
        this.stop(); // asking again would not help
        $("controls").hidden = false;
      }
      this.note(e.message, "error");
    } finally {
      this.busy = false;
    }
    if (this.again) {
      this.again = false;
      this.refresh();
    }
  }

  /** One UAV's view as a change here returned it. */
  update(view) {
    this.info.set(view.id, view);
    this.render();
    this.showFor(this.current);
    this.onChange();
  }

  /** The ids of the UAVs in an emergency. */
  emergencies() {
    return [...this.info.values()].filter((u) => u.emergency).map((u) => u.id);
  }

  /** The details panel's lines for UAV `id`: priority, emergency (with its reason), command. */
  fields(id) {
    const u = this.info.get(id);
    if (!u) return [];
    let emergency = "no";
    if (u.emergency) {
      emergency = "DECLARED";
      const e = this.audit.entries.find(
        (x) => x.target === id && (x.action === "uav.emergency" || x.action === "uav.emergency_end"),
      );
      if (e && e.action === "uav.emergency") emergency += ` — “${e.detail?.reason ?? ""}” (${e.by})`;
    }
    return [
      ["Priority", String(u.priority)],
      ["Emergency", emergency],
      ["Command", u.command ?? "none (flies its mission)"],
    ];
  }

  // --- the selection ----------------------------------------------------------------------------

  /** A click on UAV `id` in the scene (null: on nothing); `add` (shift/ctrl): toggle it in the selection. */
  pick(id, add = false) {
    if (id === null) {
      if (!add) this.setSelection([]);
      return;
    }
    if (!add) this.setSelection([id]);
    else if (this.selection.has(id)) this.setSelection([...this.selection].filter((x) => x !== id));
    else this.setSelection([...this.selection, id]);
  }

  setSelection(ids) {
    this.selection = new Set(ids);
    this.disarm();
    this.render();
  }

  /** The find field: ids separated by spaces or commas, a trailing * for every id it starts. */
  find(text) {
    const words = text.split(/[\s,]+/).filter(Boolean);
    if (!words.length) return;
    const found = [];
    const unknown = [];
    for (const w of words) {
      const hits = w.endsWith("*")
        ? [...this.info.keys()].filter((id) => id.startsWith(w.slice(0, -1))).sort()
        : this.info.has(w)
          ? [w]
          : [];
      if (hits.length) found.push(...hits);
      else unknown.push(w);
    }
    if (found.length) {
      this.setSelection([...this.selection, ...found]);
      this.onSelect(found.at(-1));
      $("controls-find").value = unknown.join(" ");
    }
    this.note(unknown.length ? `no UAV ${unknown.join(", ")} in the airspace` : "", "error");
  }

  render() {
    const ids = [...this.selection];
    $("controls-selection").replaceChildren(
      ...ids.map((id) => {
        const u = this.info.get(id);
        const drop = el("button", { type: "button", className: "drop", textContent: "×", title: "unselect" });
        drop.setAttribute("aria-label", `unselect ${id}`);
        drop.addEventListener("click", () => this.setSelection(ids.filter((x) => x !== id)));
        const name = el("button", { type: "button", className: "id", textContent: id, title: "its details" });
        name.addEventListener("click", () => this.onSelect(id));
        const state = el("span", {
          className: "state",
          textContent: u ? u.state + (u.command ? ` · ${u.command}` : "") : "gone",
        });
        const li = el("li", {}, name, state, drop);
        li.dataset.id = id;
        li.dataset.state = u ? u.state : "gone";
        li.dataset.emergency = Boolean(u?.emergency);
        return li;
      }),
    );
    $("controls-count").textContent = ids.length ? `${ids.length} selected` : "";
    $("controls-none").hidden = ids.length > 0;
    $("controls-clear").disabled = !ids.length;
    for (const command of Object.keys(VERB)) $(`controls-${command}`).disabled = !ids.length;
    const known = [...this.info.keys()].sort();
    if (known.join("\n") !== this.listed) {
      // (only when the ids changed: a list open under the find field stays open)
      this.listed = known.join("\n");
      $("controls-ids").replaceChildren(...known.map((id) => el("option", { value: id })));
    }
    $("controls-total").textContent = plural(this.info.size, "UAV");
  }

  // --- commands ---------------------------------------------------------------------------------

  commandSelected(command) {
    if (!this.selection.size) return;
    this.send(command, { uavs: [...this.selection] });
  }

  /** An "all" button: the first click arms it (for a few seconds), the second sends. */
  commandAll(command) {
    if (this.armed?.command === command) {
      this.disarm();
      this.send(command, { all: true });
      return;
    }
    this.disarm();
    const button = $(`controls-${command}-all`);
    button.textContent = `Confirm: ${command} all ${plural(this.info.size, "UAV")}`;
    button.classList.add("armed");
    button.dataset.armed = "true";
    this.armed = { command, timer: setTimeout(() => this.disarm(), CONFIRM_MS) };
  }

  disarm() {
    if (!this.armed) return;
    clearTimeout(this.armed.timer);
    const button = $(`controls-${this.armed.command}-all`);
    button.textContent = `${VERB[this.armed.command]} all`;
    button.classList.remove("armed");
    delete button.dataset.armed;
    this.armed = null;
  }

  async send(command, target) {
    const body = { command, ...target };
    const reason = $("controls-reason").value.trim();
    if (reason) body.reason = reason;
    const buttons = [...$("controls").querySelectorAll(".commands button")];
    for (const b of buttons) b.disabled = true;
    try {
      const done = await sendJson("POST", "v1/commands", body);
      const whom = target.all ? `all ${plural(done.uavs.length, "UAV")}` : done.uavs.join(", ");
      this.note(`${command} sent to ${whom}${reason ? ` (“${reason}”)` : ""}`, "ok");
      $("controls-reason").value = "";
    } catch (e) {
      this.note(e.message, "error");
    } finally {
      for (const b of buttons) b.disabled = false;
      this.render();
    }
    this.refresh();
    this.audit.refresh();
  }

  /** What the last command or change came to: the server's refusal in full. */
  note(text, kind = "ok") {
    const n = $("controls-note");
    n.textContent = text;
    n.dataset.kind = kind;
    n.hidden = !text;
  }

  // --- the UAV whose details show ---------------------------------------------------------------

  /** The per-UAV controls for `id` (null: none; hidden in a replay by main.js). */
  showFor(id) {
    const changed = id !== this.current;
    this.current = id;
    const u = id === null ? undefined : this.info.get(id);
    const box = $("uav-controls");
    box.hidden = !u || !this.on;
    if (changed) this.uavNote("");
    if (!u) return;
    box.dataset.emergency = u.emergency;
    const input = $("uav-priority");
    if (changed || (document.activeElement !== input && input.dataset.shown !== String(u.priority))) {
      input.value = String(u.priority);
      input.dataset.shown = String(u.priority);
    }
    $("uav-emergency-form").hidden = u.emergency;
    $("uav-emergency-end").hidden = !u.emergency;
  }

  async setPriority() {
    const id = this.current;
    const raw = $("uav-priority").value.trim();
    if (!/^-?\d+$/.test(raw)) {
      this.uavNote("priority: a whole number from 0 (lowest) to 1000", "error");
      return;
    }
    const before = this.info.get(id)?.priority;
    await this.change(
      "PUT",
      `v1/uavs/${encodeURIComponent(id)}/priority`,
      { priority: Number(raw) },
      (u) => `priority of ${u.id}: ${u.priority}${before !== undefined ? ` (was ${before})` : ""}`,
    );
  }

  async declare() {
    const id = this.current;
    const reason = $("uav-emergency-reason").value.trim();
    if (!reason) {
      this.uavNote("give the emergency's reason (it goes in the audit log)", "error");
      $("uav-emergency-reason").focus();
      return;
    }
    const ok = await this.change(
      "POST",
      `v1/uavs/${encodeURIComponent(id)}/emergency`,
      { reason },
      (u) => `emergency declared for ${u.id}: planned first, its way ahead cleared`,
    );
    if (ok) $("uav-emergency-reason").value = "";
  }

  endEmergency() {
    const id = this.current;
    return this.change(
      "DELETE",
      `v1/uavs/${encodeURIComponent(id)}/emergency`,
      undefined,
      (u) => `emergency of ${u.id} ended`,
    );
  }

  async change(method, path, body, said) {
    const buttons = [...$("uav-controls").querySelectorAll("button")];
    for (const b of buttons) b.disabled = true;
    let ok = false;
    try {
      const u = await sendJson(method, path, body);
      this.update(u);
      this.uavNote(said(u), "ok");
      ok = true;
    } catch (e) {
      this.uavNote(e.message, "error");
    } finally {
      for (const b of buttons) b.disabled = false;
    }
    this.audit.refresh();
    return ok;
  }

  uavNote(text, kind = "ok") {
    const n = $("uav-note");
    n.textContent = text;
    n.dataset.kind = kind;
    n.hidden = !text;
  }
}
