// The service's REST and operator-socket API as the page uses it: the token goes in
// `Authorization: Bearer` for REST and in `?access_token=` for the socket (browsers cannot set
// headers on a WebSocket). URLs are relative to the page, so a path prefix in a proxy keeps working.

const KEY = "pharos.token";

export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

export const token = {
  get: () => sessionStorage.getItem(KEY) || "",
  set: (value) => (value ? sessionStorage.setItem(KEY, value) : sessionStorage.removeItem(KEY)),
};

/** What to tell the operator about a refused request (401/403) or any other failure. */
export function explain(status, detail) {
  if (status === 401) {
    return (
      "401 — the server refused this token (" +
      (detail || "unknown or revoked") +
      "). " +
      "Paste an operator or admin token; `pharos serve` writes its admin token to .pharos/admin-token."
    );
  }
  if (status === 403) return "403 — " + (detail || "this token cannot read the airspace") + ".";
  return detail || "the server answered " + status;
}

export const get = (path) => request("GET", path);

/** `method` on `path` with `body` (JSON) if any: the response, or an ApiError that says why not
 * (a 4xx's message is the server's `error` text). */
export async function request(method, path, body = undefined) {
  const headers = {};
  const t = token.get();
  if (t) headers.Authorization = "Bearer " + t;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let response;
  try {
    response = await fetch(new URL(path, document.baseURI), {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-cache",
    });
  } catch (e) {
    throw new ApiError(0, "the server cannot be reached (" + e.message + ")");
  }
  if (!response.ok) {
    let detail = "";
    try {
      const body = await response.json();
      detail = body.error || "";
      if (response.status === 422 && Array.isArray(body.detail) && body.detail.length) {
        // "invalid request" says little: each field and what is wrong with it
        detail += ": " + body.detail.map((d) => `${d.field} — ${d.message}`).join("; ");
      }
    } catch {
      // not our JSON error body (a proxy's page): the status says enough
    }
    throw new ApiError(response.status, explain(response.status, detail));
  }
  return response;
}

export const getJson = async (path) => (await get(path)).json();
export const sendJson = async (method, path, body) => (await request(method, path, body)).json();

/**
 * The operator stream, reconnecting after drops: `onFrame(message)` for every snapshot/diff,
 * `onStatus(kind, text)` with kind "live", "waiting" or "refused" (a 44xx close: no retry);
 * `resync()` after a gap asks for a snapshot.
 */
export class OperatorSocket {
  constructor(onFrame, onStatus) {
    this.onFrame = onFrame;
    this.onStatus = onStatus;
    this.ws = null;
    this.retry = 500;
    this.closed = false;
    this.timer = 0;
    this.resyncing = false; // asked for a snapshot, none came yet
  }

  /** Ask for a snapshot (a diff did not follow the last frame), once until it comes. */
  resync() {
    if (this.resyncing || !this.ws || this.ws.readyState !== WebSocket.OPEN) return;
    this.resyncing = true;
    this.ws.send(JSON.stringify({ type: "resync" }));
  }

  open() {
    this.closed = false;
    const url = new URL("v1/airspace/ws", document.baseURI);
    url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
    const t = token.get();
    if (t) url.searchParams.set("access_token", t);
    const ws = new WebSocket(url);
    this.ws = ws;
    this.resyncing = false; // a new socket starts with a snapshot
    ws.onmessage = (event) => {
      this.retry = 500;
      const msg = JSON.parse(event.data);
      if (msg.type === "snapshot") this.resyncing = false;
      this.onFrame(msg);
    };
    ws.onopen = () => this.onStatus("live", "live");
    ws.onclose = (event) => {
      if (this.ws !== ws || this.closed) return;
      if (event.code >= 4400 && event.code < 4500) {
        this.onStatus("refused", explain(event.code - 4000, event.reason));
        return;
      }
      this.onStatus("waiting", "connection lost; reconnecting in " + (this.retry / 1000).toFixed(1) + " s");
      this.timer = setTimeout(() => this.open(), this.retry);
      this.retry = Math.min(this.retry * 2, 10000);
    };
  }

  close() {
    this.closed = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
    this.ws = null;
  }
}
