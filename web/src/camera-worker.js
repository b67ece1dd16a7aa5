// The camera feed off the page's thread: this worker holds /ws/camera and draws each frame on the
// page's canvas (an OffscreenCanvas), so neither the 3D view nor the page's work delays the
// picture. It tells the page of the link and, five times a second, of its counts.

import { Socket } from './net.js';
import { FrameDrawer } from './camera-draw.js';

let drawer = null;
let socket = null;
let timer = null;

self.onmessage = (e) => {
  const m = e.data;
  if (m.type === 'start') {
    drawer = new FrameDrawer(m.canvas);
    socket = new Socket('/ws/camera', {
      onLink: (up) => self.postMessage({ type: 'link', up }),
      onMessage: (data) => drawer.message(data),
    });
    timer = setInterval(() => self.postMessage({ type: 'stats', stats: drawer.report() }), 200);
    self.postMessage({ type: 'ready' });
  } else if (m.type === 'hash') {
    self.postMessage({ type: 'hash', id: m.id, hash: drawer ? drawer.hash() : 0 });
  } else if (m.type === 'close') {
    socket?.close();
    clearInterval(timer);
    self.close();
  }
};
