// The 3D view: the arm (the server's URDF through urdf-loader) live from /ws/state, the locked
// joint marked, a ghost arm that plays a previewed plan, and the plan's three tool paths
// coloured as the paper's Fig. 6 (healthy red, unadapted yellow, adapted blue).
//
// Frames: the URDF and the server speak the arm's base frame, z up, metres, joint positions in
// actuator radians. three.js is y up; everything robot-side hangs under one group turned -90 deg
// about x, so positions from the server are used as they come.

import * as THREE from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import URDFLoader from 'urdf-loader';

/** A letter on a round white tag, always facing the viewer, about 7 cm tall. */
function textSprite(text) {
  const c = document.createElement('canvas');
  c.width = 64;
  c.height = 64;
  const g = c.getContext('2d');
  g.fillStyle = 'rgba(255,255,255,0.92)';
  g.beginPath();
  g.arc(32, 32, 30, 0, 2 * Math.PI);
  g.fill();
  g.strokeStyle = '#334155';
  g.lineWidth = 4;
  g.stroke();
  g.fillStyle = '#0f172a';
  g.font = 'bold 40px sans-serif';
  g.textAlign = 'center';
  g.textBaseline = 'middle';
  g.fillText(text, 32, 34);
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: new THREE.CanvasTexture(c), depthTest: false }));
  sprite.scale.set(0.07, 0.07, 0.07);
  sprite.renderOrder = 2;
  return sprite;
}

export const PATH_COLOURS = { healthy: 0xe03131, unadapted: 0xf2c200, adapted: 0x1c7ed6 };

export class ArmScene {
  constructor(canvas) {
    this.canvas = canvas;
    // No preserved drawing buffer (it costs a copy per frame); `snapshot()` renders and reads
    // in one go for whoever needs the pixels.
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xeef1f5);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.01, 20);
    this.camera.position.set(1.05, 0.85, 1.2);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.set(0, 0.2, 0.2);
    this.controls.addEventListener('change', () => this.requestRender());
    // An operator who orbits or zooms keeps the view they chose.
    this.controls.addEventListener('start', () => (this.userMoved = true));
    this.controls.update();

    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x8090a0, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(1, 2, 1.5);
    this.scene.add(sun);

    // The arm's base frame (z up).
    this.base = new THREE.Group();
    this.base.rotation.x = -Math.PI / 2;
    this.scene.add(this.base);
    const grid = new THREE.GridHelper(1.6, 16, 0x8a94a6, 0xc9d0da);
    grid.rotation.x = Math.PI / 2; // GridHelper lies in y = 0; turn it into the base's z = 0
    this.base.add(grid);

    this.robot = null;
    this.ghost = null;
    this.marker = null;
    this.paths = new THREE.Group();
    this.base.add(this.paths);
    this.points = new THREE.Group();
    this.base.add(this.points);
    this.renders = 0;
    this.dirty = true;

    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    // A governor for machines without a GPU (software WebGL and compositing): when the page's
    // frames come slower than about 40 per second while the view is drawing, the view is drawn
    // less often (down to 8 Hz) so that the camera feed and the streams keep their pace; on a
    // GPU the page keeps the display's rate and the view renders at it. (Drawing at a lower
    // resolution instead was measured and did not help: the cost is per draw, not per pixel.)
    this.minIntervalMs = 0;
    let lastRender = 0;
    let lastFrame = 0;
    let frameMs = 16;
    const loop = (now) => {
      if (lastFrame) frameMs = 0.9 * frameMs + 0.1 * (now - lastFrame);
      lastFrame = now;
      if (this.dirty && now - lastRender >= this.minIntervalMs) {
        this.dirty = false;
        lastRender = now;
        this.renderer.render(this.scene, this.camera);
        this.renders += 1;
        this.minIntervalMs = frameMs > 25 ? Math.min(125, this.minIntervalMs + 10) : Math.max(0, this.minIntervalMs - 5);
      }
      this.frameMs = frameMs;
      requestAnimationFrame(loop);
    };
    requestAnimationFrame(loop);
  }

  /** Renders now and copies the view into a new 2D canvas (for tests and screenshots). */
  snapshot() {
    this.renderer.render(this.scene, this.camera);
    const src = this.canvas;
    const c = document.createElement('canvas');
    c.width = src.width;
    c.height = src.height;
    c.getContext('2d').drawImage(src, 0, 0);
    return c;
  }

  requestRender() {
    this.dirty = true;
  }

  resize() {
    const w = this.canvas.clientWidth || 1;
    const h = this.canvas.clientHeight || 1;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    if (!this.userMoved) this.frame();
    this.requestRender();
  }

  /**
   * Frames the cell: the arm stretched up (its reach, as a sphere around the shoulder), the
   * table's points and any paths fit the view with a margin, whatever the canvas's shape. Kept
   * until the operator orbits or zooms.
   */
  frame() {
    const box = new THREE.Box3();
    if (this.robot) {
      this.robot.updateMatrixWorld(true);
      box.expandByObject(this.robot);
      // The arm moves: as high as it can reach must fit (the ghost of a plan included), not
      // only today's pose. Its reach is bounded by the sum of its links' lengths.
      box.expandByPoint(new THREE.Vector3(0, 0.9 * this.reachM, 0));
      if (this.ghost?.visible) box.expandByObject(this.ghost);
    } else box.setFromCenterAndSize(new THREE.Vector3(0, 0.4, 0), new THREE.Vector3(1.2, 0.8, 1.2));
    this.points.updateMatrixWorld(true);
    this.paths.updateMatrixWorld(true);
    if (this.points.children.length) box.expandByObject(this.points);
    if (this.paths.children.length) box.expandByObject(this.paths);
    const sphere = box.getBoundingSphere(new THREE.Sphere());
    const vFov = (this.camera.fov * Math.PI) / 180;
    const hFov = 2 * Math.atan(Math.tan(vFov / 2) * this.camera.aspect);
    const fit = Math.min(vFov, hFov) / 2;
    const distance = sphere.radius / Math.sin(fit);
    const dir = new THREE.Vector3(0.75, 0.38, 0.62).normalize();
    this.framing = true;
    this.controls.target.copy(sphere.center);
    this.camera.position.copy(sphere.center).addScaledVector(dir, distance);
    this.camera.near = Math.max(0.01, distance - sphere.radius * 2);
    this.camera.far = distance + sphere.radius * 4;
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.framing = false;
    this.requestRender();
  }

  /** Where a point of the base frame (m) falls on the canvas, in CSS pixels ({x, y, inside}). */
  project(p) {
    const v = new THREE.Vector3(p[0], p[1], p[2]).applyMatrix4(this.base.matrixWorld).project(this.camera);
    const w = this.canvas.clientWidth;
    const h = this.canvas.clientHeight;
    return { x: ((v.x + 1) / 2) * w, y: ((1 - v.y) / 2) * h, inside: Math.abs(v.x) <= 1 && Math.abs(v.y) <= 1 && v.z < 1 };
  }

  /** The corners of the arm's box as drawn now (base frame, m): for tests of the framing. */
  armCorners(robot = this.robot) {
    if (!robot) return [];
    robot.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(robot);
    const inv = this.base.matrixWorld.clone().invert();
    const out = [];
    for (const x of [box.min.x, box.max.x]) for (const y of [box.min.y, box.max.y]) for (const z of [box.min.z, box.max.z]) {
      const v = new THREE.Vector3(x, y, z).applyMatrix4(inv);
      out.push([v.x, v.y, v.z]);
    }
    return out;
  }

  /** Loads the arm from URDF text (twice: the live arm and the ghost). */
  load(urdfText) {
    const loader = new URDFLoader();
    this.robot = loader.parse(urdfText);
    // Show what the arm reports, even outside its limits, rather than a clamped pose.
    for (const j of Object.values(this.robot.joints)) j.ignoreLimits = true;
    this.base.add(this.robot);
    this.reachM = Object.values(this.robot.joints).reduce((sum, j) => sum + j.position.length(), 0);
    this.ghost = loader.parse(urdfText);
    const glass = new THREE.MeshBasicMaterial({
      color: 0x60a5fa,
      transparent: true,
      opacity: 0.33,
      depthWrite: false,
    });
    this.ghost.traverse((o) => {
      if (o.isMesh) o.material = glass;
    });
    this.ghost.visible = false;
    this.base.add(this.ghost);
    this.frame();
    this.requestRender();
  }

  /** The arm's movable joints, in chain order. */
  joints(robot) {
    return Object.values(robot.joints).filter((j) => j.jointType !== 'fixed');
  }

  setJoints(robot, qDeg) {
    if (!robot) return;
    const js = this.joints(robot);
    // A still arm costs no rendering: the encoders' noise (about 0.01 deg) is far below what
    // the view can show, so a joint is only moved when it turned by 0.05 deg or more.
    const last = (robot.userData.shownDeg ||= []);
    if (qDeg.every((q, i) => last[i] !== undefined && Math.abs(q - last[i]) < 0.05)) return;
    qDeg.forEach((q, i) => {
      last[i] = q;
      js[i]?.setJointValue((q * Math.PI) / 180);
    });
    this.requestRender();
  }

  setArm(qDeg) {
    this.setJoints(this.robot, qDeg);
  }

  setGhost(qDeg) {
    if (!this.ghost) return;
    this.ghost.visible = qDeg !== null;
    if (qDeg) this.setJoints(this.ghost, qDeg);
    this.requestRender();
  }

  /** Marks joint `j` (1-based) as broken, or nothing for null. */
  markJoint(j) {
    if (this.markedJoint === j || !this.robot) return;
    this.markedJoint = j;
    if (this.marker) this.marker.removeFromParent();
    this.marker = null;
    if (j) {
      const joint = this.joints(this.robot)[j - 1];
      if (!joint) return;
      this.marker = new THREE.Mesh(
        new THREE.SphereGeometry(0.062, 24, 16),
        new THREE.MeshBasicMaterial({ color: 0xdc2626, transparent: true, opacity: 0.75 }),
      );
      joint.add(this.marker);
    }
    this.requestRender();
  }

  /** The paper's points (A, B, C) on the table, each with its letter. */
  setPoints(points) {
    this.points.clear();
    this.pointsM = points;
    for (const [name, p] of Object.entries(points)) {
      const m = new THREE.Mesh(new THREE.SphereGeometry(0.012, 12, 8), new THREE.MeshBasicMaterial({ color: 0x334155 }));
      m.position.set(p[0], p[1], p[2]);
      this.points.add(m);
      const label = textSprite(name);
      label.name = `label-${name}`;
      label.position.set(p[0], p[1], p[2] + 0.06);
      this.points.add(label);
    }
    if (!this.userMoved) this.frame();
    this.requestRender();
  }

  /** The letters drawn at the points, with where they fall on the canvas (CSS pixels). */
  labels() {
    return Object.entries(this.pointsM || {}).map(([name, p]) => ({ name, drawn: !!this.points.getObjectByName(`label-${name}`), ...this.project([p[0], p[1], p[2] + 0.06]) }));
  }

  /** The three tool paths of a plan comparison: {healthy, unadapted, adapted}, or null. */
  setPaths(plans) {
    this.paths.clear();
    if (plans) {
      for (const [name, colour] of Object.entries(PATH_COLOURS)) {
        const wps = plans[name]?.waypoints || [];
        if (wps.length < 2) continue;
        const g = new THREE.BufferGeometry().setFromPoints(wps.map((w) => new THREE.Vector3(...w.tool_position_m)));
        this.paths.add(new THREE.Line(g, new THREE.LineBasicMaterial({ color: colour })));
      }
    }
    this.requestRender();
  }
}
