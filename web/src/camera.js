// The camera view on the page: the feed drawn by a worker on an OffscreenCanvas where the browser
// has both (camera-worker.js), else on the page (camera-draw.js). `stats` are the same either
// way: frames received and drawn (into the canvas), the first frame's time, frame ages, frames
// drawn per second.

import { Socket } from './net.js';
import { FrameDrawer } from './camera-draw.js';

// The first view's worker starts with the page, so that it is up by the time the login is
// (the first frame comes sooner).
const spawn = () => new Worker(new URL('./camera-worker.js', import.meta.url), { type: 'module' });
let early = typeof Worker !== 'undefined' ? spawn() : null;

/** A fresh canvas in place of one already handed to a worker (a canvas can be handed once). */
function freshCanvas(canvas) {
  if (!canvas.dataset.offscreen) return canvas;
  const c = canvas.cloneNode(false);
  delete c.dataset.offscreen;
  canvas.replaceWith(c);
  return c;
}

export class CameraView {
  constructor(canvas, label, { onLink }) {
    this.label = label;
    this.onLink = onLink;
    this.openedAbs = performance.timeOrigin + performance.now();
    this.stats = { frames: 0, drawn: 0, lastSeq: -1, firstFrameMs: null, firstFrameSinceLoadMs: null, ageMs: null, fps: 0, ages: [] };
    this.hashes = new Map();
    this.nextHash = 0;
    this.timers = [setInterval(() => this.updateLabel(), 500)];
    this.socket = { close: () => this.close() };
    // `?camera=page` keeps the feed on the page (the fallback, tested so).
    const onPage = new URLSearchParams(location.search).get('camera') === 'page';
    canvas = freshCanvas(canvas);
    if (!onPage && typeof Worker !== 'undefined' && canvas.transferControlToOffscreen) this.startWorker(canvas);
    else {
      early?.terminate();
      early = null;
      this.startPage(canvas);
    }
  }

  startWorker(canvas) {
    this.mode = 'worker';
    const worker = early || spawn();
    early = null;
    this.worker = worker;
    // A browser that cannot run the worker (no module workers, say) gets the page's drawing.
    const fallBack = () => {
      if (this.worker !== worker || this.ready) return;
      worker.terminate();
      this.worker = null;
      this.startPage(freshCanvas(canvas));
    };
    worker.onerror = fallBack;
    this.timers.push(setTimeout(fallBack, 4000));
    worker.onmessage = (e) => this.fromWorker(e.data);
    const offscreen = canvas.transferControlToOffscreen();
    canvas.dataset.offscreen = '1';
    worker.postMessage({ type: 'start', canvas: offscreen }, [offscreen]);
  }

  startPage(canvas) {
    this.mode = 'page';
    this.drawer = new FrameDrawer(canvas);
    this.pageSocket = new Socket('/ws/camera', { onLink: this.onLink, onMessage: (data) => this.drawer.message(data) });
    this.timers.push(setInterval(() => this.take(this.drawer.report()), 200));
  }

  /** Stops the feed (logout): the socket, the worker, the timers. */
  close() {
    for (const t of this.timers) clearInterval(t);
    this.timers = [];
    this.pageSocket?.close();
    if (this.worker) {
      this.worker.postMessage({ type: 'close' });
      const w = this.worker;
      setTimeout(() => w.terminate(), 1000);
      this.worker = null;
    }
  }

  fromWorker(m) {
    if (m.type === 'ready') this.ready = true;
    else if (m.type === 'link') this.onLink?.(m.up);
    else if (m.type === 'stats') this.take(m.stats);
    else if (m.type === 'hash') {
      this.hashes.get(m.id)?.(m.hash);
      this.hashes.delete(m.id);
    }
  }

  take(r) {
    const s = this.stats;
    Object.assign(s, { frames: r.frames, drawn: r.drawn, lastSeq: r.lastSeq, ageMs: r.ageMs, fps: r.fps, lastDrawnAbs: r.lastDrawnAbs });
    if (r.firstFrameAbs !== null && s.firstFrameMs === null) {
      s.firstFrameMs = r.firstFrameAbs - this.openedAbs; // since the view was made
      s.firstFrameSinceLoadMs = r.firstFrameAbs - performance.timeOrigin; // since the page began to load
    }
    s.ages.push(...r.ages);
    if (s.ages.length > 4000) s.ages.splice(0, s.ages.length - 2000);
  }

  /** A fingerprint of the picture now (a promise). */
  hash() {
    if (this.mode === 'page') return Promise.resolve(this.drawer.hash());
    const id = this.nextHash++;
    return new Promise((resolve) => {
      this.hashes.set(id, resolve);
      this.worker?.postMessage({ type: 'hash', id });
    });
  }

  updateLabel() {
    if (this.stats.drawn === 0) {
      this.label.textContent = 'no frames yet';
      return;
    }
    // The picture's age keeps counting when nothing arrives (the server down, the camera dead):
    // a frozen picture says how old it is, in red.
    const sinceMs = this.stats.lastDrawnAbs === null ? 0 : performance.timeOrigin + performance.now() - this.stats.lastDrawnAbs;
    const stale = sinceMs > 1500;
    this.label.dataset.stale = String(stale);
    if (stale) {
      this.label.textContent = `no new frame for ${(sinceMs / 1000).toFixed(0)} s · the picture is old (frame ${this.stats.lastSeq})`;
      return;
    }
    const age = this.stats.ageMs === null ? '' : ` · ${Math.max(0, this.stats.ageMs).toFixed(0)} ms old`;
    this.label.textContent = `${this.stats.fps} fps${age} · frame ${this.stats.lastSeq}`;
  }
}
