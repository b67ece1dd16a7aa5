// The server's public API: JSON over HTTP (the session cookie travels by itself) and two
// WebSockets that reconnect by themselves.

/** An API refusal: the server's `{"error", "detail"}` and the HTTP status. */
export class ApiError extends Error {
  constructor(status, code, detail) {
    super(detail || code || `HTTP ${status}`);
    this.status = status;
    this.code = code;
  }
}

/** Calls the API; resolves to the JSON body (or null), rejects with an ApiError. */
export async function api(method, path, body) {
  const init = { method, credentials: 'same-origin', headers: {} };
  // Every request that changes something is JSON, a body or not: the server refuses a
  // cookie-authenticated one that is not (it is how another site's form would look).
  if (body !== undefined || method !== 'GET') {
    init.headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body ?? {});
  }
  let res;
  try {
    res = await fetch(path, init);
  } catch (e) {
    throw new ApiError(0, 'network', `the server did not answer (${e.message})`);
  }
  const text = await res.text();
  let json = null;
  if (text) {
    try {
      json = JSON.parse(text);
    } catch {
      json = null;
    }
  }
  if (!res.ok) throw new ApiError(res.status, json?.error, json?.detail);
  return json;
}

/**
 * A WebSocket that comes back by itself: after a drop it retries with a growing pause
 * (0.5 s up to 5 s) and reports each change of link through `onLink(up)`.
 */
export class Socket {
  constructor(path, { onMessage, onLink, binaryType = 'blob' }) {
    this.path = path;
    this.onMessage = onMessage;
    this.onLink = onLink;
    this.binaryType = binaryType;
    this.delayMs = 500;
    this.closed = false;
    this.ws = null;
    this.open();
  }

  open() {
    if (this.closed) return;
    const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
    const ws = new WebSocket(`${proto}//${location.host}${this.path}`);
    ws.binaryType = this.binaryType;
    this.ws = ws;
    ws.onopen = () => {
      this.delayMs = 500;
      this.onLink?.(true);
    };
    ws.onmessage = (ev) => this.onMessage(ev.data);
    ws.onclose = () => {
      if (this.ws !== ws) return;
      this.onLink?.(false);
      if (this.closed) return;
      setTimeout(() => this.open(), this.delayMs);
      this.delayMs = Math.min(this.delayMs * 2, 5000);
    };
    // An error is followed by close, which retries.
    ws.onerror = () => {};
  }

  close() {
    this.closed = true;
    this.ws?.close();
  }
}
