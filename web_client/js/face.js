// face.js — the face panel: jaw opening and the strongest expression coefficients.
//
// The jaw opening is the rotation of joint 22 (`body` group, any rotation format)
// about the head's x axis (SMPL-X opens the jaw with a positive x rotation). The five
// expression coefficients of largest magnitude are shown as bars named from
// `ready.expression_names` (expr_000 … expr_099).

import { JAW_JOINT, rotationToAxisAngle } from "./protocol.js";

const TOP_N = 5;
const EXPR_SCALE = 3; // coefficients are typically within ±3

export class FacePanel {
  constructor(root) {
    this.root = root;
    this.canvas = root.querySelector("#face-mouth");
    this.jawText = root.querySelector("#face-jaw");
    this.list = root.querySelector("#face-expr");
    this.names = [];
    this.rows = [];
    for (let i = 0; i < TOP_N; i++) {
      const row = document.createElement("div");
      row.className = "expr-row";
      row.innerHTML = '<span class="expr-name">–</span><span class="expr-track"><span class="expr-bar"></span></span><span class="expr-value"></span>';
      this.list.appendChild(row);
      this.rows.push({
        row,
        name: row.querySelector(".expr-name"),
        bar: row.querySelector(".expr-bar"),
        value: row.querySelector(".expr-value"),
      });
    }
    this.jaw = 0;
    this.top = [];
    this.drawMouth(0);
  }

  setNames(names) {
    this.names = Array.isArray(names) ? names : [];
  }

  /** Shows one frame; `layout` locates the `body` and `face` groups in `values`. */
  update(values, layout) {
    let jaw = null;
    const body = layout.groups.find((g) => g.name === "body");
    if (body) {
      const at = body.offset + (JAW_JOINT - body.first_joint) * body.components;
      const aa = rotationToAxisAngle(values.subarray(at, at + body.components), layout.rotation);
      jaw = Math.max(0, aa[0]);
    }
    const face = layout.groups.find((g) => g.name === "face");
    let top = [];
    if (face) {
      const coeffs = values.subarray(face.offset, face.offset + face.len);
      top = Array.from(coeffs, (v, i) => ({ i, v }))
        .sort((a, b) => Math.abs(b.v) - Math.abs(a.v))
        .slice(0, TOP_N);
    }
    this.show(jaw, top);
  }

  show(jaw, top) {
    this.jaw = jaw;
    this.top = top;
    this.jawText.textContent = jaw === null ? "jaw: –" : `jaw ${((jaw * 180) / Math.PI).toFixed(1)}°`;
    this.drawMouth(jaw ?? 0);
    this.rows.forEach((r, k) => {
      const e = top[k];
      if (!e) {
        r.name.textContent = "–";
        r.value.textContent = "";
        r.bar.style.width = "0%";
        r.row.dataset.name = "";
        return;
      }
      const name = this.names[e.i] || `expr_${String(e.i).padStart(3, "0")}`;
      r.name.textContent = name;
      r.row.dataset.name = name;
      r.value.textContent = e.v.toFixed(2);
      r.bar.style.width = `${Math.min(100, (Math.abs(e.v) / EXPR_SCALE) * 100).toFixed(1)}%`;
      r.bar.classList.toggle("negative", e.v < 0);
    });
  }

  clear() {
    this.show(null, []);
  }

  drawMouth(jaw) {
    const c = this.canvas;
    const g = c.getContext("2d");
    const w = c.width;
    const h = c.height;
    g.clearRect(0, 0, w, h);
    // Head outline and eyes.
    g.strokeStyle = "#8b96a5";
    g.lineWidth = 2;
    g.beginPath();
    g.ellipse(w / 2, h / 2, w * 0.36, h * 0.44, 0, 0, 2 * Math.PI);
    g.stroke();
    g.fillStyle = "#8b96a5";
    for (const x of [0.37, 0.63]) {
      g.beginPath();
      g.arc(w * x, h * 0.4, w * 0.035, 0, 2 * Math.PI);
      g.fill();
    }
    // Mouth: its height follows the jaw angle (≈ 0.35 rad is wide open).
    const open = Math.min(1, jaw / 0.35);
    g.fillStyle = "#ff7a6b";
    g.beginPath();
    g.ellipse(w / 2, h * 0.7, w * 0.13, Math.max(1.5, h * 0.12 * open), 0, 0, 2 * Math.PI);
    g.fill();
  }
}
