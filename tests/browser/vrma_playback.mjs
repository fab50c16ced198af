// vrma_playback.mjs — plays a server-written .vrma on VRM avatars with three.js and
// @pixiv/three-vrm-animation in headless Chromium, driven by tests/tests/vrma_playback.rs.
//
//   node tests/browser/vrma_playback.mjs --vrma motion.vrma --expect expect.json \
//     --avatar a.vrm [--avatar b.vrm ...] [--chromium /usr/bin/chromium]
//
// `expect.json`: {"frames": [{"frame": k, "bones": {"<vrm bone>": [x, y, z, w], ...}, "aa": w}]}
// with every bone's local rotation at frame k (the server's `vrm` group). For each avatar and
// frame the page seeks the animation to k / 30 s and compares the world direction of a few
// bones (parent bone → child bone, raw skeleton) with forward kinematics of the expected
// rotations over the bones that avatar has, applied to its rest direction; and the `aa`
// expression weight. Prints `FAIL: ...` per failed check and a last line `RESULT {json}`;
// exits 0 only if every check passed. Serves node_modules and the files itself on loopback.

import { readFile } from "node:fs/promises";
import { createServer } from "node:http";
import { basename, extname, join, normalize } from "node:path";
import { fileURLToPath } from "node:url";
import { parseArgs } from "node:util";

import { chromium } from "playwright-core";

const { values: opts } = parseArgs({
  options: {
    vrma: { type: "string" },
    expect: { type: "string" },
    avatar: { type: "string", multiple: true },
    chromium: { type: "string", default: "/usr/bin/chromium" },
    "tolerance-degrees": { type: "string", default: "0.5" },
  },
});
if (!opts.vrma || !opts.expect || !opts.avatar?.length) {
  console.error("usage: node vrma_playback.mjs --vrma F.vrma --expect F.json --avatar A.vrm [--avatar B.vrm]");
  process.exit(2);
}

const here = fileURLToPath(new URL(".", import.meta.url));
const modules = join(here, "node_modules");
const files = new Map([["motion.vrma", opts.vrma], ...opts.avatar.map((a) => [basename(a), a])]);
const TYPES = { ".js": "text/javascript", ".html": "text/html" };

const PAGE = `<!doctype html><meta charset="utf-8"><title>vrma playback</title>
<script type="importmap">{"imports": {
  "three": "/m/three/build/three.module.js",
  "three/addons/": "/m/three/examples/jsm/",
  "@pixiv/three-vrm": "/m/@pixiv/three-vrm/lib/three-vrm.module.js",
  "@pixiv/three-vrm-animation": "/m/@pixiv/three-vrm-animation/lib/three-vrm-animation.module.js"
}}</script>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { VRMLoaderPlugin, VRMUtils, VRMHumanBoneParentMap } from "@pixiv/three-vrm";
import { VRMAnimationLoaderPlugin, createVRMAnimationClip } from "@pixiv/three-vrm-animation";

const SEGMENTS = [
  ["chest", "neck"], ["neck", "head"], ["leftShoulder", "leftUpperArm"],
  ["leftUpperArm", "leftLowerArm"], ["leftLowerArm", "leftHand"],
  ["rightUpperArm", "rightLowerArm"], ["rightLowerArm", "rightHand"],
  ["leftUpperLeg", "leftLowerLeg"], ["leftLowerLeg", "leftFoot"],
  ["rightUpperLeg", "rightLowerLeg"], ["rightLowerLeg", "rightFoot"],
];

function loader() {
  const l = new GLTFLoader();
  l.register((p) => new VRMLoaderPlugin(p));
  l.register((p) => new VRMAnimationLoaderPlugin(p));
  return l;
}

function worldPosition(vrm, bone) {
  return vrm.humanoid.getRawBoneNode(bone).getWorldPosition(new THREE.Vector3());
}

// The world rotation of \`bone\` from the expected local rotations, over the avatar's bones.
function expectedWorld(vrm, bones, bone) {
  const chain = [];
  for (let b = bone; b != null; b = VRMHumanBoneParentMap[b]) {
    if (vrm.humanoid.getNormalizedBoneNode(b) != null) chain.unshift(b);
  }
  const q = new THREE.Quaternion();
  for (const b of chain) q.multiply(new THREE.Quaternion().fromArray(bones[b]));
  return q;
}

window.play = async (avatar, expect) => {
  const vrm = (await loader().loadAsync("/f/" + avatar)).userData.vrm;
  if (vrm.meta.metaVersion === "0") VRMUtils.rotateVRM0(vrm);
  const scene = new THREE.Scene();
  scene.add(vrm.scene);
  vrm.update(0);
  scene.updateMatrixWorld(true);
  const segments = SEGMENTS.filter(([a, b]) => vrm.humanoid.getRawBoneNode(a) && vrm.humanoid.getRawBoneNode(b));
  const rest = segments.map(([a, b]) => worldPosition(vrm, b).sub(worldPosition(vrm, a)).normalize());
  const vrma = (await loader().loadAsync("/f/motion.vrma")).userData.vrmAnimations[0];
  const mixer = new THREE.AnimationMixer(vrm.scene);
  mixer.clipAction(createVRMAnimationClip(vrma, vrm)).play();
  const out = { avatar, metaVersion: vrm.meta.metaVersion, segments: segments.map((s) => s.join(">")), frames: [] };
  for (const f of expect.frames) {
    mixer.setTime(f.frame / 30);
    vrm.update(0);
    scene.updateMatrixWorld(true);
    const angles = segments.map(([a, b], i) => {
      const got = worldPosition(vrm, b).sub(worldPosition(vrm, a)).normalize();
      const want = rest[i].clone().applyQuaternion(expectedWorld(vrm, f.bones, a));
      const moved = THREE.MathUtils.radToDeg(rest[i].angleTo(want));
      return { error: THREE.MathUtils.radToDeg(got.angleTo(want)), moved };
    });
    const aa = vrm.expressionManager?.getExpression("aa") ? vrm.expressionManager.getValue("aa") : null;
    out.frames.push({ frame: f.frame, angles, aa, expectedAa: f.aa });
  }
  return out;
};
window.ready = true;
</script>`;

const server = createServer(async (req, res) => {
  try {
    const path = decodeURIComponent(new URL(req.url, "http://x").pathname);
    let file = null;
    if (path === "/") {
      res.writeHead(200, { "content-type": "text/html" }).end(PAGE);
      return;
    } else if (path.startsWith("/m/")) {
      file = normalize(join(modules, path.slice(3)));
      if (!file.startsWith(modules)) file = null;
    } else if (path.startsWith("/f/")) {
      file = files.get(path.slice(3)) ?? null;
    }
    if (file == null) throw new Error("not found");
    const body = await readFile(file);
    res.writeHead(200, { "content-type": TYPES[extname(file)] ?? "application/octet-stream" }).end(body);
  } catch {
    res.writeHead(404).end();
  }
});
await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
const url = `http://127.0.0.1:${server.address().port}/`;

const expect = JSON.parse(await readFile(opts.expect, "utf8"));
const tolerance = Number(opts["tolerance-degrees"]);
const failures = [];
const result = { checks: 0, failures, avatars: [], pageErrors: [] };
const check = (ok, what) => {
  result.checks += 1;
  if (!ok) {
    failures.push(what);
    console.log(`FAIL: ${what}`);
  }
};

const browser = await chromium.launch({ executablePath: opts.chromium, headless: true, args: ["--no-sandbox"] });
try {
  const page = await browser.newPage();
  page.on("pageerror", (e) => result.pageErrors.push(String(e)));
  await page.goto(url);
  await page.waitForFunction(() => window.ready === true, null, { timeout: 30_000 });
  for (const avatar of opts.avatar.map((a) => basename(a))) {
    const r = await page.evaluate(([a, e]) => window.play(a, e), [avatar, expect]);
    result.avatars.push(r);
    check(r.segments.length >= 8, `${avatar}: only ${r.segments.length} segments`);
    for (const f of r.frames) {
      f.angles.forEach((a, i) => {
        check(a.error < tolerance, `${avatar} frame ${f.frame} ${r.segments[i]}: ${a.error.toFixed(3)}° from FK`);
      });
      if (f.aa !== null) {
        check(Math.abs(f.aa - f.expectedAa) < 1e-3, `${avatar} frame ${f.frame}: aa ${f.aa} vs ${f.expectedAa}`);
      }
    }
  }
  check(result.pageErrors.length === 0, `page errors: ${result.pageErrors.join("; ")}`);
} finally {
  await browser.close();
  server.close();
}
console.log(`RESULT ${JSON.stringify(result)}`);
process.exit(failures.length === 0 ? 0 : 1);
