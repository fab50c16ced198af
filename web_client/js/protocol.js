// protocol.js — the mambatalk streaming protocol v1 as seen by a browser client.
//
// Mirrors the Rust crate `mambatalk-protocol` (protocol/src) and docs/PROTOCOL.md:
// client message builders, the frame layout (§6), JSON `frames` and binary `MTF1`
// batch decoding (§5.2, §7), the frame clock (§8) and PCM16 encoding (§4.2).
// Pure functions only: no DOM, no sockets.

export const PROTOCOL_VERSION = 1;
export const STREAM_PATH = "/v1/stream";
export const FPS = 30;
export const NUM_JOINTS = 55;
export const MIN_SAMPLE_RATE = 8000;
export const MAX_SAMPLE_RATE = 48000;
export const MAX_SPEAKER_ID = 24;
export const MAX_INTENSITY = 2.0;

/** SMPL-X joint names in pose order (Appendix A; `ready.joint_names`). */
export const JOINT_NAMES = [
  "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
  "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
  "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
  "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf",
  "left_index1", "left_index2", "left_index3", "left_middle1", "left_middle2",
  "left_middle3", "left_pinky1", "left_pinky2", "left_pinky3", "left_ring1", "left_ring2",
  "left_ring3", "left_thumb1", "left_thumb2", "left_thumb3", "right_index1",
  "right_index2", "right_index3", "right_middle1", "right_middle2", "right_middle3",
  "right_pinky1", "right_pinky2", "right_pinky3", "right_ring1", "right_ring2",
  "right_ring3", "right_thumb1", "right_thumb2", "right_thumb3",
];

/** Parent of each joint (-1 for the root), as `JOINT_PARENTS` in skeleton.rs. */
export const JOINT_PARENTS = [
  -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, // body
  15, 15, 15, // jaw, eyes
  20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38, // left hand
  21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53, // right hand
];

export const JAW_JOINT = 22;
export const CONTACT_NAMES = ["left_ankle", "right_ankle", "left_foot", "right_foot"];

/** Rotation formats, in binary code order (flags bits 8–9). */
export const ROTATIONS = ["axis_angle", "quaternion", "rot6d", "matrix"];
const ROTATION_COMPONENTS = { axis_angle: 3, quaternion: 4, rot6d: 6, matrix: 9 };

/** Channel groups in wire order (§6.1); `bit` is the binary flag bit. */
export const GROUPS = [
  { name: "body", items: 25, rotation: true, firstJoint: 0 },
  { name: "hands", items: 30, rotation: true, firstJoint: 25 },
  { name: "face", items: 100, components: 1 },
  { name: "trans", items: 1, components: 3 },
  { name: "contacts", items: 4, components: 1 },
  { name: "joint_positions", items: 55, components: 3, firstJoint: 0 },
  // 55 VRM bone quaternions (w, x, y, z), [hips x, y, z, 0], [aa, 0, 0, 0] (§6.3). Sent in
  // `start` only when on, as the crate does.
  { name: "vrm", items: 57, components: 4, optIn: true },
].map((g, i) => ({ ...g, bit: 1 << i }));

export const ERROR_CLOSE_CODES = {
  bad_json: 4400, unknown_type: 4400, bad_field: 4400, unexpected_message: 4400,
  audio_before_start: 4400, unsupported_version: 4400, unsupported_rate: 4400,
  unsupported_encoding: 4400, bad_channels: 4400, odd_byte_count: 4400,
  non_finite_audio: 4400, empty_audio: 4400, bad_words: 4400, binary_after_end: 4400,
  unknown_session: 4400, bad_resume: 4400, unauthorized: 4401, idle_timeout: 4408,
  message_too_large: 4413, session_too_long: 4413, too_many_sessions: 4429,
  slow_consumer: 4429, shutting_down: 1001, session_taken_over: 4409, internal: 4500,
};

/** A client-side protocol violation by the server (the page reports it as an error). */
export class ProtocolViolation extends Error {
  constructor(message) {
    super(message);
    this.name = "ProtocolViolation";
  }
}

// ---------------------------------------------------------------- frame clock (§8)

/** time_code(i) = floor(i × sr / 30), exact below 2^53. */
export function timeCode(frame, sampleRate) {
  return Math.floor((frame * sampleRate) / FPS);
}

/** frame_count(n) = ceil(n × 30 / sr): frames that exist for n received samples. */
export function frameCount(samples, sampleRate) {
  if (sampleRate <= 0) return 0;
  return Math.floor((samples * FPS + sampleRate - 1) / sampleRate);
}

/** The last frame whose time code is ≤ `sample` (−1 if none): ceil((s+1)·30/sr) − 1. */
export function lastFrameAtOrBefore(sample, sampleRate) {
  if (sample < 0) return -1;
  return frameCount(Math.floor(sample) + 1, sampleRate) - 1;
}

// ---------------------------------------------------------------- layout (§6)

/** Floats per item of `group` under `rotation`. */
export function groupComponents(group, rotation) {
  return group.rotation ? ROTATION_COMPONENTS[rotation] : group.components;
}

/**
 * The frame layout for a set of enabled groups (`{body: true, ...}`) and a rotation:
 * `{rotation, floatsPerFrame, flags, groups: [{name, offset, len, items, components,
 * first_joint?}]}` — the same shape as `ready.layout.groups`.
 */
export function makeLayout(channels, rotation) {
  const code = ROTATIONS.indexOf(rotation);
  if (code < 0) throw new ProtocolViolation(`unknown rotation format "${rotation}"`);
  const groups = [];
  let offset = 0;
  let flags = code << 8;
  for (const g of GROUPS) {
    if (!channels[g.name]) continue;
    const components = groupComponents(g, rotation);
    const entry = { name: g.name, offset, len: g.items * components, items: g.items, components };
    if (g.firstJoint !== undefined) entry.first_joint = g.firstJoint;
    groups.push(entry);
    offset += entry.len;
    flags |= g.bit;
  }
  return { rotation, floatsPerFrame: offset, flags, groups };
}

/** The layout encoded by binary header flags; throws on reserved bits / no group. */
export function layoutFromFlags(flags) {
  if ((flags & ~0x037f) !== 0 || (flags & 0x7f) === 0) {
    throw new ProtocolViolation(`bad frame flags 0x${flags.toString(16).padStart(4, "0")}`);
  }
  const channels = {};
  for (const g of GROUPS) channels[g.name] = (flags & g.bit) !== 0;
  return makeLayout(channels, ROTATIONS[(flags >> 8) & 3]);
}

/**
 * Checks `ready.layout` against the layout expected from the enabled groups and the
 * echoed rotation (§5.1: a decoder SHOULD reject a disagreeing layout).
 */
export function checkReadyLayout(ready, channels) {
  const expected = makeLayout(channels, ready.rotation);
  const got = ready.layout;
  const same =
    got && got.floats_per_frame === expected.floatsPerFrame &&
    Array.isArray(got.groups) && got.groups.length === expected.groups.length &&
    expected.groups.every((e, i) => {
      const g = got.groups[i];
      return g && g.name === e.name && g.offset === e.offset && g.len === e.len &&
        g.items === e.items && g.components === e.components &&
        (g.first_joint ?? undefined) === e.first_joint;
    });
  if (!same) {
    throw new ProtocolViolation("ready.layout disagrees with the requested channel groups and rotation");
  }
  return expected;
}

// ---------------------------------------------------------------- client messages (§4)

/**
 * The `start` message, with the fields in the order of the crate's `StartWire`.
 * `opts`: {sampleRate, channels?, encoding?, rotation?, format?, groups: {body,...},
 * speaker?, intensity?, token?, wordWaitMs?, resume?: {sessionId, lastFrame}}.
 */
export function startMessage(opts) {
  const groups = opts.groups;
  const msg = {
    type: "start",
    version: PROTOCOL_VERSION,
    sample_rate: opts.sampleRate,
    channels: opts.channels ?? 1,
    encoding: opts.encoding ?? "pcm_s16le",
    rotation: opts.rotation ?? "axis_angle",
    format: opts.format ?? "json",
  };
  for (const g of GROUPS) if (!g.optIn || groups[g.name]) msg[g.name] = Boolean(groups[g.name]);
  if (opts.speaker !== undefined && opts.speaker !== null) msg.speaker = opts.speaker;
  if (opts.intensity !== undefined && opts.intensity !== null) msg.intensity = opts.intensity;
  if (opts.token) msg.token = opts.token;
  if (opts.wordWaitMs) msg.word_wait_ms = opts.wordWaitMs;
  if (opts.resume) {
    msg.resume = { session_id: opts.resume.sessionId, last_frame: opts.resume.lastFrame ?? null };
  }
  return JSON.stringify(msg);
}

/** `control` (§4.6): at least one of speaker / intensity. */
export function controlMessage({ speaker, intensity }) {
  const msg = { type: "control" };
  if (speaker !== undefined && speaker !== null) msg.speaker = speaker;
  if (intensity !== undefined && intensity !== null) msg.intensity = intensity;
  return JSON.stringify(msg);
}

/** `words` in shape 1 (§4.3): `[{word, start, end}]` seconds, plus an optional offset. */
export function wordsMessage(words, offset = 0) {
  const msg = { type: "words" };
  if (offset > 0) msg.offset = offset;
  msg.words = words.map((w) => ({ word: w.word, start: w.start, end: w.end }));
  return JSON.stringify(msg);
}

/**
 * Spreads a typed transcript evenly over `[0, duration]` s: word k gets the k-th
 * equal slot (90 % of it, leaving a short gap). Empty text gives [].
 */
export function spreadWords(text, duration) {
  const tokens = text.split(/\s+/).filter((t) => t.length > 0);
  if (tokens.length === 0 || !(duration > 0)) return [];
  const slot = duration / tokens.length;
  const r = (x) => Math.round(x * 1000) / 1000;
  return tokens.map((word, k) => ({ word, start: r(k * slot), end: r(k * slot + 0.9 * slot) }));
}

export const endMessage = () => JSON.stringify({ type: "end" });
export const interruptMessage = () => JSON.stringify({ type: "interrupt" });
export const pingMessage = (id) => JSON.stringify(id === undefined ? { type: "ping" } : { type: "ping", id });

// ---------------------------------------------------------------- audio (§4.2)

/**
 * Float samples → PCM s16le bytes, exactly as the crate's `encode_pcm`:
 * clamp to [−1, 1], × 32767, round half away from zero, NaN → 0.
 */
export function floatToPcm16(samples) {
  const out = new Int16Array(samples.length);
  for (let i = 0; i < samples.length; i++) out[i] = pcm16Sample(samples[i]);
  return out;
}

export function pcm16Sample(s) {
  if (Number.isNaN(s)) return 0;
  const v = Math.min(1, Math.max(-1, s)) * 32767;
  return v < 0 ? -Math.round(-v) : Math.round(v);
}

/** Int16Array → little-endian bytes (independent of host byte order). */
export function int16ToLeBytes(pcm) {
  const buf = new ArrayBuffer(pcm.length * 2);
  const dv = new DataView(buf);
  for (let i = 0; i < pcm.length; i++) dv.setInt16(2 * i, pcm[i], true);
  return buf;
}

// ---------------------------------------------------------------- server messages (§5)

/** Parses a server text message; returns the object (it has a string `type`). */
export function parseServerText(text) {
  let msg;
  try {
    msg = JSON.parse(text);
  } catch (e) {
    throw new ProtocolViolation(`server sent invalid JSON: ${e.message}`);
  }
  if (msg === null || typeof msg !== "object" || Array.isArray(msg) || typeof msg.type !== "string") {
    throw new ProtocolViolation("server message is not a JSON object with a string type");
  }
  return msg;
}

/**
 * A decoded frame batch: `{first, count, layout, timeCodes: number[], frames:
 * Float32Array[]}` where frame k holds `layout.floatsPerFrame` floats.
 */
function checkBatch(first, layout, timeCodes, frames) {
  if (timeCodes.length === 0) throw new ProtocolViolation("empty frame batch");
  for (let i = 1; i < timeCodes.length; i++) {
    if (!(timeCodes[i] > timeCodes[i - 1])) {
      throw new ProtocolViolation(`frame time codes not strictly increasing at ${i}`);
    }
  }
  for (let k = 0; k < frames.length; k++) {
    const f = frames[k];
    for (let j = 0; j < f.length; j++) {
      if (!Number.isFinite(f[j])) throw new ProtocolViolation(`non-finite value in frame ${first + k} at ${j}`);
    }
  }
  return { first, count: timeCodes.length, layout, timeCodes, frames };
}

/** Decodes a JSON `frames` message object (§5.2). */
export function decodeJsonFrames(msg) {
  const { first, count, rotation, time_codes: timeCodes, frames } = msg;
  if (!Number.isInteger(first) || first < 0) throw new ProtocolViolation("frames.first is not a non-negative integer");
  if (!Number.isInteger(count) || count < 1) throw new ProtocolViolation("frames.count is not a positive integer");
  if (!ROTATIONS.includes(rotation)) throw new ProtocolViolation(`frames.rotation "${rotation}" unknown`);
  if (!Array.isArray(timeCodes) || timeCodes.length !== count) throw new ProtocolViolation("frames.time_codes length differs from count");
  if (!Array.isArray(frames) || frames.length !== count) throw new ProtocolViolation("frames.frames length differs from count");
  if (!timeCodes.every((t) => Number.isInteger(t) && t >= 0)) throw new ProtocolViolation("frames.time_codes must be non-negative integers");
  const f0 = frames[0];
  if (f0 === null || typeof f0 !== "object") throw new ProtocolViolation("frames[0] is not an object");
  const channels = {};
  for (const g of GROUPS) channels[g.name] = f0[g.name] !== undefined && f0[g.name] !== null;
  const layout = makeLayout(channels, rotation);
  if (layout.groups.length === 0) throw new ProtocolViolation("frames[0] has no channel group");
  const out = frames.map((frame, i) => {
    if (frame === null || typeof frame !== "object") throw new ProtocolViolation(`frames[${i}] is not an object`);
    const values = new Float32Array(layout.floatsPerFrame);
    for (const g of GROUPS) {
      const present = frame[g.name] !== undefined && frame[g.name] !== null;
      if (present !== Boolean(channels[g.name])) throw new ProtocolViolation(`frames[${i}]: channel groups differ from frames[0]`);
    }
    for (const g of layout.groups) {
      const arr = frame[g.name];
      if (!Array.isArray(arr) || arr.length !== g.len) {
        throw new ProtocolViolation(`frames[${i}].${g.name}: expected ${g.len} numbers`);
      }
      for (let j = 0; j < g.len; j++) {
        if (typeof arr[j] !== "number") throw new ProtocolViolation(`frames[${i}].${g.name}[${j}] is not a number`);
        values[g.offset + j] = arr[j];
      }
    }
    return values;
  });
  return checkBatch(first, layout, timeCodes, out);
}

/** Decodes a binary `MTF1` frame batch (§7); every MUST-reject rule is enforced. */
export function decodeBinaryFrames(buffer) {
  const bytes = new Uint8Array(buffer);
  if (bytes.length >= 4 && !(bytes[0] === 0x4d && bytes[1] === 0x54 && bytes[2] === 0x46 && bytes[3] === 0x31)) {
    throw new ProtocolViolation("binary frame batch: bad magic (expected MTF1)");
  }
  if (bytes.length < 24) throw new ProtocolViolation(`binary frame batch: ${bytes.length} bytes, shorter than the 24-byte header`);
  const dv = new DataView(buffer);
  const version = dv.getUint16(4, true);
  if (version !== 1) throw new ProtocolViolation(`binary frame batch: unsupported version ${version}`);
  const layout = layoutFromFlags(dv.getUint16(6, true));
  const first = Number(dv.getBigUint64(8, true));
  const count = dv.getUint32(16, true);
  const fpf = dv.getUint32(20, true);
  if (fpf !== layout.floatsPerFrame) {
    throw new ProtocolViolation(`binary frame batch: F = ${fpf}, flags imply ${layout.floatsPerFrame}`);
  }
  if (count === 0) throw new ProtocolViolation("empty frame batch");
  const needed = 24 + count * (8 + 4 * fpf);
  if (bytes.length !== needed) {
    throw new ProtocolViolation(`binary frame batch: ${bytes.length} bytes, header implies ${needed}`);
  }
  const timeCodes = new Array(count);
  for (let k = 0; k < count; k++) timeCodes[k] = Number(dv.getBigUint64(24 + 8 * k, true));
  const base = 24 + 8 * count;
  const frames = new Array(count);
  for (let k = 0; k < count; k++) {
    const values = new Float32Array(fpf);
    const at = base + 4 * fpf * k;
    for (let j = 0; j < fpf; j++) values[j] = dv.getFloat32(at + 4 * j, true);
    frames[k] = values;
  }
  return checkBatch(first, layout, timeCodes, frames);
}

/** Whether two layouts carry the same groups and rotation. */
export function sameLayout(a, b) {
  return a.flags === b.flags && a.floatsPerFrame === b.floatsPerFrame;
}

/** The float range `[offset, offset + len)` of group `name`, or null. */
export function groupRange(layout, name) {
  const g = layout.groups.find((x) => x.name === name);
  return g ? [g.offset, g.offset + g.len] : null;
}

// ---------------------------------------------------------------- rotations (§6.2)

/** Any wire rotation (`values` = its floats) → axis-angle `[x, y, z]`. */
export function rotationToAxisAngle(values, rotation) {
  switch (rotation) {
    case "axis_angle":
      return [values[0], values[1], values[2]];
    case "quaternion": {
      const [w, x, y, z] = values;
      const s = Math.hypot(x, y, z);
      if (s < 1e-9) return [0, 0, 0];
      const theta = 2 * Math.atan2(s, w);
      return [(x / s) * theta, (y / s) * theta, (z / s) * theta];
    }
    case "rot6d":
      return matrixToAxisAngle(rot6dToMatrix(values));
    case "matrix":
      return matrixToAxisAngle(values);
    default:
      throw new ProtocolViolation(`unknown rotation format "${rotation}"`);
  }
}

/** Gram–Schmidt on the two transmitted rows (§6.2); degenerate input → identity. */
export function rot6dToMatrix(v) {
  const a = [v[0], v[1], v[2]];
  const b = [v[3], v[4], v[5]];
  const na = Math.hypot(...a);
  if (!(na > 1e-12)) return [1, 0, 0, 0, 1, 0, 0, 0, 1];
  const r0 = a.map((c) => c / na);
  const d = r0[0] * b[0] + r0[1] * b[1] + r0[2] * b[2];
  const u = [b[0] - d * r0[0], b[1] - d * r0[1], b[2] - d * r0[2]];
  const nu = Math.hypot(...u);
  if (!(nu > 1e-12)) return [1, 0, 0, 0, 1, 0, 0, 0, 1];
  const r1 = u.map((c) => c / nu);
  const r2 = [r0[1] * r1[2] - r0[2] * r1[1], r0[2] * r1[0] - r0[0] * r1[2], r0[0] * r1[1] - r0[1] * r1[0]];
  return [...r0, ...r1, ...r2];
}

/** Row-major rotation matrix → axis-angle (robust near 0 and π). */
export function matrixToAxisAngle(m) {
  const trace = m[0] + m[4] + m[8];
  const cos = Math.min(1, Math.max(-1, (trace - 1) / 2));
  const theta = Math.acos(cos);
  const rx = m[7] - m[5];
  const ry = m[2] - m[6];
  const rz = m[3] - m[1];
  const sin2 = Math.hypot(rx, ry, rz); // = 2 sin θ
  if (theta < 1e-6) return [rx / 2, ry / 2, rz / 2];
  if (sin2 > 1e-6) {
    const k = theta / sin2;
    return [rx * k, ry * k, rz * k];
  }
  // θ ≈ π: axis from the diagonal.
  const xx = Math.sqrt(Math.max(0, (m[0] + 1) / 2));
  const yy = Math.sqrt(Math.max(0, (m[4] + 1) / 2));
  const zz = Math.sqrt(Math.max(0, (m[8] + 1) / 2));
  const axis = [xx, Math.sign(m[1] || 1) * yy, Math.sign(m[2] || 1) * zz];
  return axis.map((c) => c * theta);
}
