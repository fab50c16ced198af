// skeleton.js — Canvas 2D perspective view of the 55-joint SMPL-X skeleton.
//
// Bones are drawn from the server's `joint_positions` (SMPL-X model space: right-
// handed, +Y up, the body faces +Z) and the parents table. An orbit camera looks at a
// target fitted to the first pose: drag to orbit, wheel to zoom, double-click or
// resetCamera() to reset. Segments (bones and the ground grid) are clipped at the near
// plane and drawn far to near.

import { JOINT_NAMES, JOINT_PARENTS, NUM_JOINTS } from "./protocol.js";

const FOV_Y = (40 * Math.PI) / 180;
const NEAR = 0.05;
const DEFAULT_VIEW = { yaw: 0.35, pitch: 0.12, distance: 3.4 };

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => {
  const l = Math.hypot(a[0], a[1], a[2]) || 1;
  return [a[0] / l, a[1] / l, a[2] / l];
};

function sideColor(joint) {
  const name = JOINT_NAMES[joint];
  if (name.startsWith("left_")) return "#4da3ff";
  if (name.startsWith("right_")) return "#ff7a6b";
  return "#e6e6e6";
}

export class SkeletonView {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.positions = null; // Float32Array(165) or null
    this.contacts = null;
    this.label = "";
    this.target = [0, 0.9, 0];
    this.groundY = 0;
    this.fitted = false;
    this.view = { ...DEFAULT_VIEW };
    this.dirty = true;
    this.bindInput();
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  bindInput() {
    const c = this.canvas;
    let drag = null;
    c.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY };
      c.setPointerCapture(e.pointerId);
    });
    c.addEventListener("pointermove", (e) => {
      if (!drag) return;
      this.view.yaw -= (e.clientX - drag.x) * 0.008;
      this.view.pitch = Math.max(-1.45, Math.min(1.45, this.view.pitch + (e.clientY - drag.y) * 0.008));
      drag = { x: e.clientX, y: e.clientY };
      this.dirty = true;
    });
    const end = () => {
      drag = null;
    };
    c.addEventListener("pointerup", end);
    c.addEventListener("pointercancel", end);
    c.addEventListener(
      "wheel",
      (e) => {
        e.preventDefault();
        this.view.distance = Math.max(0.4, Math.min(30, this.view.distance * Math.exp(e.deltaY * 0.0012)));
        this.dirty = true;
      },
      { passive: false },
    );
    c.addEventListener("dblclick", () => this.resetCamera());
  }

  /** Back to the default orbit; the target is refitted on the next pose. */
  resetCamera() {
    this.view = { ...DEFAULT_VIEW };
    this.fitted = false;
    this.dirty = true;
  }

  /** Forgets the pose (new session). */
  clear() {
    this.positions = null;
    this.contacts = null;
    this.label = "";
    this.fitted = false;
    this.dirty = true;
  }

  resize() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    this.dirty = true;
  }

  /** Sets the pose to draw: 55 × xyz metres, optional 4 contact probabilities. */
  setPose(positions, contacts, label) {
    this.positions = positions;
    this.contacts = contacts || null;
    this.label = label || "";
    if (positions && !this.fitted) this.fit(positions);
    this.dirty = true;
  }

  fit(p) {
    let minY = Infinity;
    let maxY = -Infinity;
    let sx = 0;
    let sz = 0;
    for (let j = 0; j < NUM_JOINTS; j++) {
      minY = Math.min(minY, p[3 * j + 1]);
      maxY = Math.max(maxY, p[3 * j + 1]);
      sx += p[3 * j];
      sz += p[3 * j + 2];
    }
    if (!Number.isFinite(minY)) return;
    this.groundY = minY - 0.02;
    this.target = [sx / NUM_JOINTS, (minY + maxY) / 2, sz / NUM_JOINTS];
    const height = Math.max(0.5, maxY - minY);
    this.view.distance = Math.max(DEFAULT_VIEW.distance * (height / 1.7), 1);
    this.fitted = true;
  }

  camera() {
    const { yaw, pitch, distance } = this.view;
    const t = this.target;
    const eye = [
      t[0] + distance * Math.cos(pitch) * Math.sin(yaw),
      t[1] + distance * Math.sin(pitch),
      t[2] + distance * Math.cos(pitch) * Math.cos(yaw),
    ];
    const f = norm(sub(t, eye));
    const r = norm(cross(f, [0, 1, 0]));
    const u = cross(r, f);
    const h = this.canvas.height;
    return { eye, f, r, u, focal: h / 2 / Math.tan(FOV_Y / 2), cx: this.canvas.width / 2, cy: h / 2 };
  }

  toCamera(cam, p) {
    const d = sub(p, cam.eye);
    return [dot(d, cam.r), dot(d, cam.u), dot(d, cam.f)];
  }

  project(cam, c) {
    return [cam.cx + (cam.focal * c[0]) / c[2], cam.cy - (cam.focal * c[1]) / c[2]];
  }

  /** A camera-space segment clipped to z > NEAR, or null. */
  clip(a, b) {
    if (a[2] < NEAR && b[2] < NEAR) return null;
    if (a[2] >= NEAR && b[2] >= NEAR) return [a, b];
    const t = (NEAR - a[2]) / (b[2] - a[2]);
    const m = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), NEAR];
    return a[2] < NEAR ? [m, b] : [a, m];
  }

  /** Draws if something changed; cheap to call every animation frame. */
  render() {
    if (!this.dirty) return;
    this.dirty = false;
    const g = this.ctx;
    const { width: w, height: h } = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    g.fillStyle = "#14171c";
    g.fillRect(0, 0, w, h);
    const cam = this.camera();
    const segs = [];

    // Ground grid: 4 m × 4 m, 0.5 m spacing, under the target.
    const gx = Math.round(this.target[0] * 2) / 2;
    const gz = Math.round(this.target[2] * 2) / 2;
    for (let k = -4; k <= 4; k++) {
      const o = k * 0.5;
      const style = k === 0 ? "#3d4654" : "#2a313b";
      segs.push({ a: [gx + o, this.groundY, gz - 2], b: [gx + o, this.groundY, gz + 2], color: style, width: 1 });
      segs.push({ a: [gx - 2, this.groundY, gz + o], b: [gx + 2, this.groundY, gz + o], color: style, width: 1 });
    }

    const p = this.positions;
    const joints = [];
    if (p) {
      for (let j = 0; j < NUM_JOINTS; j++) joints.push([p[3 * j], p[3 * j + 1], p[3 * j + 2]]);
      for (let j = 1; j < NUM_JOINTS; j++) {
        const hand = j >= 25;
        segs.push({ a: joints[JOINT_PARENTS[j]], b: joints[j], color: sideColor(j), width: hand ? 0.012 : 0.03, bone: true });
      }
    }

    const items = [];
    for (const s of segs) {
      const c = this.clip(this.toCamera(cam, s.a), this.toCamera(cam, s.b));
      if (c) items.push({ ...s, c, z: (c[0][2] + c[1][2]) / 2 });
    }
    if (p) {
      joints.forEach((q, j) => {
        const c = this.toCamera(cam, q);
        if (c[2] > NEAR) items.push({ dot: true, j, c, z: c[2] });
      });
    }
    items.sort((x, y) => y.z - x.z);

    g.lineCap = "round";
    for (const it of items) {
      if (it.dot) {
        const [x, y] = this.project(cam, it.c);
        const hand = it.j >= 25;
        const radius = Math.max(1, (cam.focal * (hand ? 0.008 : 0.02)) / it.z);
        let color = sideColor(it.j);
        const contactIndex = [7, 8, 10, 11].indexOf(it.j);
        if (this.contacts && contactIndex >= 0 && this.contacts[contactIndex] > 0.5) color = "#7dff9a";
        g.fillStyle = color;
        g.beginPath();
        g.arc(x, y, radius, 0, 2 * Math.PI);
        g.fill();
      } else {
        const [x0, y0] = this.project(cam, it.c[0]);
        const [x1, y1] = this.project(cam, it.c[1]);
        g.strokeStyle = it.color;
        g.lineWidth = it.bone ? Math.max(1, (cam.focal * it.width) / it.z) : dpr;
        g.beginPath();
        g.moveTo(x0, y0);
        g.lineTo(x1, y1);
        g.stroke();
      }
    }

    g.fillStyle = "#8b96a5";
    g.font = `${12 * dpr}px system-ui, sans-serif`;
    g.fillText(p ? this.label : "waiting for frames…", 10 * dpr, 20 * dpr);
  }
}
