// avatar.js — the avatar view: a VRM model (three.js + @pixiv/three-vrm, loaded through
// the page's import map from web_client/node_modules/) driven by the server's `vrm`
// channel group (docs/PROTOCOL.md §6.3).
//
// Each frame sets every normalized bone's local rotation to the frame's quaternion
// (slerped toward the next frame), the `aa` expression, and moves the normalized hips by
// the hips translation's change since the session's first frame, scaled to the avatar
// (its rest hips height over the server's 0.9354 m). Relative, so that the avatar starts
// standing on the ground whatever absolute height the model's translation has. VRM 0.x models face −Z: the scene is turned with VRMUtils.rotateVRM0 and
// the values get the half turn about Y, (w, x, y, z) → (w, −x, y, −z), (x, y, z) → (−x, y, −z).
// This module is imported dynamically by main.js only when the packages are installed.

import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { VRMLoaderPlugin, VRMUtils } from "@pixiv/three-vrm";

const SERVER_REST_HIPS_Y = 0.9354; // §6.3: the server skeleton's rest hips height above the ground
const HIPS_ITEM = 55;
const EXPRESSION_ITEM = 56;
const WATCHED = ["rightUpperArm", "rightLowerArm", "leftUpperArm", "leftLowerArm", "head", "hips"];

export class AvatarView {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
    this.renderer.setClearColor(0x1b1f24, 1);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(30, 1, 0.05, 50);
    this.camera.position.set(0, 1.2, 3.2);
    this.target = new THREE.Vector3(0, 0.9, 0);
    this.camera.lookAt(this.target);
    const sun = new THREE.DirectionalLight(0xffffff, 2.2);
    sun.position.set(1, 2, 3);
    this.scene.add(sun, new THREE.AmbientLight(0xffffff, 0.9));
    const grid = new THREE.GridHelper(4, 16, 0x3a4350, 0x2a3038);
    this.scene.add(grid);
    this.lastRender = null;
    this.hipsStart = null; // the hips translation of the session's first frame
    this.vrm = null;
    this.name = null;
    this.boneNames = null;
    this.nodes = null; // normalized bone node (or null) per wire bone index
    this.hipsRest = null;
    this.scale = 1;
    this.framesApplied = 0;
    this.frameIndex = null;
    this.aa = 0;
    this.quat = new THREE.Quaternion();
    this.quatNext = new THREE.Quaternion();
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  resize() {
    const w = this.canvas.clientWidth;
    const h = this.canvas.clientHeight;
    if (w === 0 || h === 0) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  /** Loads a VRM from a URL or an ArrayBuffer; replaces the current one. */
  async load(source, name) {
    const loader = new GLTFLoader();
    loader.register((parser) => new VRMLoaderPlugin(parser));
    const gltf = typeof source === "string" ? await loader.loadAsync(source) : await loader.parseAsync(source, "");
    const vrm = gltf.userData.vrm;
    if (!vrm || !vrm.humanoid) throw new Error(`${name} is not a VRM humanoid`);
    if (this.vrm) {
      this.scene.remove(this.vrm.scene);
      VRMUtils.deepDispose(this.vrm.scene);
    }
    this.v0 = vrm.meta && vrm.meta.metaVersion === "0";
    if (this.v0) VRMUtils.rotateVRM0(vrm);
    vrm.scene.traverse((o) => {
      o.frustumCulled = false;
    });
    this.scene.add(vrm.scene);
    this.vrm = vrm;
    this.name = name;
    const hips = vrm.humanoid.getNormalizedBoneNode("hips");
    this.hipsRest = hips ? hips.position.clone() : null;
    this.scale = this.hipsRest && this.hipsRest.y > 0 ? this.hipsRest.y / SERVER_REST_HIPS_Y : 1;
    this.bindBones();
    vrm.update(0);
    this.fitCamera();
    return { name, metaVersion: vrm.meta ? vrm.meta.metaVersion : null, title: vrm.meta ? vrm.meta.name || vrm.meta.title : null };
  }

  fitCamera() {
    const box = new THREE.Box3().setFromObject(this.vrm.scene);
    const size = box.getSize(new THREE.Vector3());
    const center = box.getCenter(new THREE.Vector3());
    const height = Math.max(0.3, size.y);
    this.target.set(center.x, box.min.y + height * 0.55, center.z);
    const distance = (height * 0.62) / Math.tan(THREE.MathUtils.degToRad(this.camera.fov / 2));
    this.camera.position.set(this.target.x + distance * 0.25, this.target.y + height * 0.05, this.target.z + distance);
    this.camera.lookAt(this.target);
  }

  /** The wire bone order (`ready.vrm_bone_names`). */
  setBoneNames(names) {
    this.boneNames = Array.isArray(names) ? names.slice() : null;
    this.bindBones();
  }

  bindBones() {
    if (!this.vrm || !this.boneNames) {
      this.nodes = null;
      return;
    }
    this.nodes = this.boneNames.map((n) => this.vrm.humanoid.getNormalizedBoneNode(n) || null);
  }

  /** Back to the rest pose (a new session). */
  clear() {
    this.framesApplied = 0;
    this.frameIndex = null;
    this.hipsStart = null;
    if (!this.vrm) return;
    this.vrm.humanoid.resetNormalizedPose();
    this.setAa(0);
  }

  setAa(w) {
    this.aa = w;
    const em = this.vrm && this.vrm.expressionManager;
    if (em && em.getExpression("aa")) em.setValue("aa", w);
  }

  /**
   * Applies the `vrm` group of frame `a` (flat values, group range [from, to)), slerped
   * toward frame `b` (or null) by `alpha`.
   */
  setPose(a, b, alpha, range, index) {
    if (!this.vrm || !this.nodes) return;
    const from = range[0];
    const flip = this.v0 ? -1 : 1;
    const q = this.quat;
    const qn = this.quatNext;
    for (let k = 0; k < this.nodes.length; k++) {
      const node = this.nodes[k];
      if (!node) continue;
      const o = from + 4 * k;
      q.set(flip * a[o + 1], a[o + 2], flip * a[o + 3], a[o]);
      if (b) {
        qn.set(flip * b[o + 1], b[o + 2], flip * b[o + 3], b[o]);
        q.slerp(qn, alpha);
      }
      node.quaternion.copy(q).normalize();
    }
    const hips = this.vrm.humanoid.getNormalizedBoneNode("hips");
    if (hips && this.hipsRest) {
      const o = from + 4 * HIPS_ITEM;
      const lerp = (i) => (b ? a[o + i] + (b[o + i] - a[o + i]) * alpha : a[o + i]);
      const t = [lerp(0), lerp(1), lerp(2)];
      if (!this.hipsStart) this.hipsStart = t;
      const d = t.map((v, i) => (v - this.hipsStart[i]) * this.scale);
      hips.position.set(this.hipsRest.x + flip * d[0], this.hipsRest.y + d[1], this.hipsRest.z + flip * d[2]);
    }
    const e = from + 4 * EXPRESSION_ITEM;
    const aa = b ? a[e] + (b[e] - a[e]) * alpha : a[e];
    this.setAa(Math.min(1, Math.max(0, aa)));
    this.framesApplied += 1;
    this.frameIndex = index;
  }

  render() {
    const now = performance.now();
    const dt = this.lastRender === null ? 0 : Math.min(0.1, (now - this.lastRender) / 1000);
    this.lastRender = now;
    if (this.vrm) this.vrm.update(dt);
    this.renderer.render(this.scene, this.camera);
  }

  /** A plain copy for tests (`window.__avatarState`). */
  state() {
    const bones = {};
    if (this.vrm) {
      for (const n of WATCHED) {
        const node = this.vrm.humanoid.getNormalizedBoneNode(n);
        if (node) bones[n] = node.quaternion.toArray();
      }
    }
    const em = this.vrm && this.vrm.expressionManager;
    return {
      loaded: Boolean(this.vrm),
      name: this.name,
      metaVersion: this.vrm && this.vrm.meta ? this.vrm.meta.metaVersion : null,
      hasAa: Boolean(em && em.getExpression("aa")),
      aa: em && em.getExpression("aa") ? em.getValue("aa") : this.aa,
      bones,
      hipsRest: this.hipsRest ? this.hipsRest.toArray() : null,
      hipsPosition: this.vrm && this.vrm.humanoid.getNormalizedBoneNode("hips") ? this.vrm.humanoid.getNormalizedBoneNode("hips").position.toArray() : null,
      scale: this.scale,
      framesApplied: this.framesApplied,
      frameIndex: this.frameIndex,
    };
  }
}
