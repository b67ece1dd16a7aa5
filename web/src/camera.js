// The camera view on the page: the feed drawn by a worker on an OffscreenCanvas where the browser
// has both (camera-worker.js), else on the page (camera-draw.js). `stats` are the same either
// way: frames received and drawn, the first frame's time, frame ages, frames drawn per second.

import { Socket } from './net.js';
import { FrameDrawer } from './camera-draw.js';

export class CameraView {
  constructor(canvas, label, { onLink }) {
    this.label = label;
    this.openedAbs = performance.timeOrigin + performance.now();
    this.stats = { frames: 0, drawn: 0, lastSeq: -1, firstFrameMs: null, firstFrameSinceLoadMs: null, ageMs: null, fps: 0, ages: [] };
    this.hashes = new Map();
    this.nextHash = 0;
    // `?camera=page` keeps the feed on the page (the fallback, tested so).
    const onPage = new URLSearchParams(location.search).get('camera') === 'page';
    if (!onPage && typeof Worker !== 'undefined' && canvas.transferControlToOffscreen) {
      this.mode = 'worker';
      this.worker = new Worker(new URL('./camera-worker.js', import.meta.url), { type: 'module' });
      this.worker.onmessage = (e) => this.fromWorker(e.data, onLink);
      const offscreen = canvas.transferControlToOffscreen();
      this.worker.postMessage({ type: 'start', canvas: offscreen }, [offscreen]);
      this.socket = { close: () => this.worker.postMessage({ type: 'close' }) };
    } else {
      this.mode = 'page';
      this.drawer = new FrameDrawer(canvas);
      this.socket = new Socket('/ws/camera', { onLink, onMessage: (data) => this.drawer.message(data) });
      setInterval(() => this.take(this.drawer.report()), 200);
    }
    setInterval(() => this.updateLabel(), 500);
  }

  fromWorker(m, onLink) {
    if (m.type === 'link') onLink?.(m.up);
    else if (m.type === 'stats') this.take(m.stats);
    else if (m.type === 'hash') {
      this.hashes.get(m.id)?.(m.hash);
      this.hashes.delete(m.id);
    }
  }

  take(r) {
    const s = this.stats;
    Object.assign(s, { frames: r.frames, drawn: r.drawn, lastSeq: r.lastSeq, ageMs: r.ageMs, fps: r.fps });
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
      this.worker.postMessage({ type: 'hash', id });
    });
  }

  updateLabel() {
    if (this.stats.drawn === 0) {
      this.label.textContent = 'no frames yet';
      return;
    }
    const age = this.stats.ageMs === null ? '' : ` · ${Math.max(0, this.stats.ageMs).toFixed(0)} ms old`;
    this.label.textContent = `${this.stats.fps} fps${age} · frame ${this.stats.lastSeq}`;
  }
}
