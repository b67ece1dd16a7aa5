// Drawing the camera feed: /ws/camera sends each frame's overlay (JSON text) then its JPEG
// (binary). A FrameDrawer decodes the JPEG (createImageBitmap, off the main thread), draws it and
// its overlay on a canvas, and counts. While one frame decodes only the newest waiting frame is
// kept, so a slow device shows the latest picture and never falls behind the stream. It runs in
// a worker on an OffscreenCanvas (camera-worker.js), or on the page where that is missing.
// Times are absolute (performance.timeOrigin + now), so the page and a worker agree.

const absNow = () => performance.timeOrigin + performance.now();

export class FrameDrawer {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext('2d');
    this.overlay = null;
    this.pending = null; // [overlay, blob] waiting to be decoded
    this.decoding = false;
    this.stats = { frames: 0, drawn: 0, lastSeq: -1, firstFrameAbs: null, lastDrawnAbs: null, ageMs: null };
    this.ages = []; // frame ages at draw, ms, not yet reported
    this.window = []; // draw times of the last second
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
    const now = absNow();
    this.stats.drawn += 1;
    if (this.stats.firstFrameAbs === null) this.stats.firstFrameAbs = now;
    this.stats.lastDrawnAbs = now;
    if (overlay) {
      this.stats.lastSeq = overlay.seq;
      if (overlay.t_unix) {
        const age = Date.now() - overlay.t_unix * 1000;
        this.stats.ageMs = age;
        this.ages.push(age);
        if (this.ages.length > 2000) this.ages.splice(0, 1000);
      }
    }
    this.window.push(now);
  }

  /** The counts, the frames drawn in the last second, and the ages since the last report. */
  report() {
    const now = absNow();
    while (this.window.length && this.window[0] < now - 1000) this.window.shift();
    const ages = this.ages;
    this.ages = [];
    return { ...this.stats, fps: this.window.length, ages };
  }

  /** A fingerprint of the canvas's pixels (for tests: frames that change change it). */
  hash() {
    const { canvas, ctx } = this;
    const d = ctx.getImageData(0, 0, canvas.width, canvas.height).data;
    let h = 0;
    for (let i = 0; i < d.length; i += 16) h = (h * 31 + d[i]) >>> 0;
    return h;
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
