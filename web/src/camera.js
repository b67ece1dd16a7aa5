// The camera feed: /ws/camera sends each frame's overlay (JSON text) then its JPEG (binary).
// Frames are decoded off the main thread (createImageBitmap) and drawn with their overlay; while
// one decodes, only the newest waiting frame is kept, so a slow tablet shows the latest picture
// and never falls behind the stream.

import { Socket } from './net.js';

export class CameraView {
  constructor(canvas, label, { onLink }) {
    this.canvas = canvas;
    this.ctx = canvas.getContext('2d');
    this.label = label;
    this.overlay = null;
    this.pending = null; // [overlay, blob] waiting to be decoded
    this.decoding = false;
    this.stats = { frames: 0, drawn: 0, lastSeq: -1, firstFrameMs: null, ageMs: null, fps: 0 };
    this.window = []; // draw times of the last second
    this.openedAt = performance.now();
    this.socket = new Socket('/ws/camera', {
      onLink,
      onMessage: (data) => this.message(data),
    });
    setInterval(() => this.updateLabel(), 500);
  }

  message(data) {
    if (typeof data === 'string') {
      try {
        this.overlay = JSON.parse(data);
      } catch {
        this.overlay = null;
      }
      return;
    }
    this.stats.frames += 1;
    this.pending = [this.overlay, data];
    this.overlay = null;
    if (!this.decoding) this.decodeNext();
  }

  async decodeNext() {
    const next = this.pending;
    if (!next) return;
    this.pending = null;
    this.decoding = true;
    try {
      const bitmap = await createImageBitmap(next[1]);
      this.draw(bitmap, next[0]);
      bitmap.close();
    } catch {
      // A frame that does not decode is skipped; the next one replaces it.
    }
    this.decoding = false;
    if (this.pending) this.decodeNext();
  }

  draw(bitmap, overlay) {
    const { canvas, ctx } = this;
    if (canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
      canvas.width = bitmap.width;
      canvas.height = bitmap.height;
    }
    ctx.drawImage(bitmap, 0, 0);
    if (overlay) drawOverlay(ctx, overlay);
    const now = performance.now();
    this.stats.drawn += 1;
    if (this.stats.firstFrameMs === null) {
      this.stats.firstFrameMs = now - this.openedAt; // since the socket was opened
      this.stats.firstFrameSinceLoadMs = now; // since the page began to load
    }
    if (overlay?.t_unix) (this.stats.ages ||= []).push(Date.now() - overlay.t_unix * 1000);
    if (this.stats.ages?.length > 2000) this.stats.ages.splice(0, 1000);
    if (overlay) {
      this.stats.lastSeq = overlay.seq;
      if (overlay.t_unix) this.stats.ageMs = Date.now() - overlay.t_unix * 1000;
    }
    this.window.push(now);
    while (this.window.length && this.window[0] < now - 1000) this.window.shift();
    this.stats.fps = this.window.length;
  }

  updateLabel() {
    const now = performance.now();
    while (this.window.length && this.window[0] < now - 1000) this.window.shift();
    this.stats.fps = this.window.length;
    if (this.stats.drawn === 0) {
      this.label.textContent = 'no frames yet';
      return;
    }
    const age = this.stats.ageMs === null ? '' : ` · ${Math.max(0, this.stats.ageMs).toFixed(0)} ms old`;
    this.label.textContent = `${this.stats.fps} fps${age} · frame ${this.stats.lastSeq}`;
  }
}

function polygon(ctx, pts) {
  ctx.beginPath();
  pts.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
  ctx.closePath();
  ctx.stroke();
}

/** Tag outlines and ids (green), the measured pose's axes (x red, y green, z blue), the tag
 * where the calibration and the believed joints put it (dashed cyan). */
export function drawOverlay(ctx, o) {
  ctx.save();
  ctx.lineWidth = 2;
  ctx.font = 'bold 16px system-ui, sans-serif';
  for (const t of o.tags || []) {
    ctx.strokeStyle = '#4ade80';
    polygon(ctx, t.corners_px);
    const [x, y] = t.corners_px[3];
    ctx.fillStyle = '#4ade80';
    ctx.fillText(`id ${t.id}`, x, y - 6);
  }
  // Dashed over the seen outline, so that both show where they agree.
  if (o.predicted_corners_px) {
    ctx.setLineDash([5, 5]);
    ctx.strokeStyle = '#22d3ee';
    polygon(ctx, o.predicted_corners_px);
    ctx.setLineDash([]);
  }
  if (o.axes_px) {
    const [origin, ...tips] = o.axes_px;
    ['#ef4444', '#22c55e', '#3b82f6'].forEach((colour, i) => {
      ctx.strokeStyle = colour;
      ctx.beginPath();
      ctx.moveTo(origin[0], origin[1]);
      ctx.lineTo(tips[i][0], tips[i][1]);
      ctx.stroke();
    });
  }
  ctx.restore();
}
