// main.js — wiring of the mambatalk web client: settings, input modes, the session,
// the frame player, the views, the status panel and the read-only `window.mambatalk`
// state for tests.
//
// Sync model: capture starts after `ready`; the audio is played back (file mode, or the
// optional mic monitor) `latency_ms + jitter margin` later, and each frame is shown when
// that delayed audio clock reaches the frame's time code (player.js).

import { AudioEngine } from "./audio.js";
import { FacePanel } from "./face.js";
import { FramePlayer } from "./player.js";
import { MAX_INTENSITY, MAX_SPEAKER_ID, STREAM_PATH, groupRange, spreadWords, wordsMessage } from "./protocol.js";
import { Session } from "./session.js";
import { SkeletonView } from "./skeleton.js";
import { RateMeter, StatusPanel } from "./status.js";

const $ = (id) => document.getElementById(id);

// The channel groups this page asks for: joint positions for the skeleton, body for
// the jaw (joint 22), face for the expressions, contacts to mark the feet; and the VRM
// humanoid group (§6.3) when the avatar view is available.
const GROUPS = { body: true, hands: false, face: true, trans: false, contacts: true, joint_positions: true };
const DEFAULT_AVATAR = { url: "avatars/Godette_vrm_v4.vrm", name: "Godette" };
const ENABLE_AVATAR_NOTE = "skeleton only: run `npm ci --prefix web_client` on the server to enable the avatar view";
const WORD_SECONDS = 0.4; // mic mode: assumed speaking pace for typed words

const ui = {
  connect: $("connect"),
  disconnect: $("disconnect"),
  modeMic: $("mode-mic"),
  modeFile: $("mode-file"),
  monitor: $("monitor"),
  fileInput: $("file-input"),
  fileName: $("file-name"),
  dropZone: $("drop-zone"),
  words: $("words"),
  wordsSend: $("words-send"),
  wordsStatus: $("words-status"),
  url: $("settings-url"),
  token: $("settings-token"),
  speaker: $("settings-speaker"),
  format: $("settings-format"),
  rotation: $("settings-rotation"),
  jitter: $("settings-jitter"),
  intensity: $("settings-intensity"),
  intensityValue: $("settings-intensity-value"),
  delay: $("status-delay"),
  tabAvatar: $("tab-avatar"),
  tabSkeleton: $("tab-skeleton"),
  avatarPane: $("avatar-pane"),
  skeletonPane: $("skeleton-pane"),
  avatarNote: $("avatar-note"),
  avatarInput: $("avatar-input"),
  avatarName: $("avatar-name"),
  avatarCredit: $("avatar-credit"),
};

const status = new StatusPanel(document);
const skeleton = new SkeletonView($("skeleton"));
const face = new FacePanel($("face"));
const player = new FramePlayer();
const receivedMeter = new RateMeter();
const displayedMeter = new RateMeter();

const state = {
  connection: "disconnected",
  session: null,
  file: null, // {name, bytes: ArrayBuffer}
  fileBuffer: null, // decoded AudioBuffer of the current session
  mode: "mic",
  ready: null,
  layout: null,
  delayS: null,
  emissionMs: null,
  rttMs: null,
  errors: [],
  lastError: null,
  lastStatus: null,
  done: null,
  capturing: false,
  clockSample: null, // the stream sample being heard (the audio clock), last tick
  inputPeak: 0, // peak |sample| (0..1) of the captured audio over about the last second
  inputPeakAt: 0,
  avatar: null, // the AvatarView once its modules loaded, else null
  view: "skeleton", // the visible tab
};

/** Tracks the input level: the peak of the captured chunks, held for 1 s. */
function noteLevel(pcm) {
  let m = 0;
  for (let i = 0; i < pcm.length; i++) {
    const a = pcm[i] < 0 ? -pcm[i] : pcm[i];
    if (a > m) m = a;
  }
  const peak = Math.min(1, m / 32767);
  const now = performance.now();
  if (peak >= state.inputPeak || now - state.inputPeakAt > 1000) {
    state.inputPeak = peak;
    state.inputPeakAt = now;
  }
}

const audio = new AudioEngine({
  onChunk: (pcm) => {
    noteLevel(pcm);
    if (state.session) state.session.sendAudio(pcm);
  },
  onStopped: () => {
    state.capturing = false;
    if (state.session) state.session.end();
    updateButtons();
  },
});

// ------------------------------------------------------------------ settings

function defaultUrl() {
  const params = new URLSearchParams(location.search);
  if (params.get("url")) return params.get("url");
  if (location.protocol === "https:" || location.protocol === "http:") {
    return `${location.protocol === "https:" ? "wss:" : "ws:"}//${location.host}${STREAM_PATH}`;
  }
  return `ws://localhost:8080${STREAM_PATH}`;
}

function initSettings() {
  const params = new URLSearchParams(location.search);
  ui.url.value = defaultUrl();
  if (params.get("format") === "binary" || params.get("format") === "json") ui.format.value = params.get("format");
  if (params.get("rotation")) ui.rotation.value = params.get("rotation");
  if (params.get("speaker") !== null) ui.speaker.value = params.get("speaker");
  if (params.get("mode") === "file") ui.modeFile.checked = true;
  state.mode = ui.modeFile.checked ? "file" : "mic";
}

/** The speaker field: undefined (server default), an id 0..=24, or an error string. */
function readSpeaker() {
  const raw = ui.speaker.value.trim();
  if (raw === "") return { value: undefined };
  const n = Number(raw);
  if (!Number.isInteger(n) || n < 0 || n > MAX_SPEAKER_ID) return { error: `speaker must be an integer 0..${MAX_SPEAKER_ID}` };
  return { value: n };
}

function readIntensity() {
  const v = Number(ui.intensity.value);
  return Math.min(MAX_INTENSITY, Math.max(0, Number.isFinite(v) ? v : 1));
}

// ------------------------------------------------------------------ errors

function reportError(code, message, fromServer = false) {
  const e = { code, message, fromServer, at: Date.now() };
  state.lastError = e;
  state.errors.push(e);
  if (state.errors.length > 50) state.errors.shift();
  status.showError(code, message);
}

// ------------------------------------------------------------------ connecting

async function connect() {
  if (state.session && state.session.active) return;
  await avatarInit;
  status.hideError();
  const speaker = readSpeaker();
  if (speaker.error) return reportError("settings", speaker.error);
  const url = ui.url.value.trim();
  if (!/^wss?:\/\//i.test(url)) return reportError("settings", "the server URL must start with ws:// or wss://");
  state.mode = ui.modeFile.checked ? "file" : "mic";
  if (state.mode === "file" && !state.file) return reportError("no_file", "choose or drop an audio file first");

  setConnection("connecting", "starting audio");
  ui.connect.disabled = true;
  try {
    await audio.init();
  } catch (e) {
    setConnection("error", "audio");
    return reportError("audio", `cannot start Web Audio: ${e.message}`);
  }
  state.fileBuffer = null;
  if (state.mode === "file") {
    try {
      state.fileBuffer = await audio.decode(state.file.bytes);
    } catch (e) {
      setConnection("error", "file");
      return reportError("file_decode", `cannot decode ${state.file.name}: ${e.message || e}`);
    }
  }

  audio.abort();
  state.capturing = false;
  player.reset(audio.sampleRate);
  skeleton.clear();
  face.clear();
  if (state.avatar) state.avatar.clear();
  receivedMeter.reset();
  displayedMeter.reset();
  Object.assign(state, { clockSample: null, inputPeak: 0, inputPeakAt: 0, ready: null, layout: null, delayS: null, emissionMs: null, rttMs: null, lastStatus: null, done: null });
  ui.delay.textContent = "–";

  const token = ui.token.value.trim();
  const session = new Session({
    url,
    start: {
      sampleRate: audio.sampleRate,
      channels: 1,
      encoding: "pcm_s16le",
      rotation: ui.rotation.value,
      format: ui.format.value,
      groups: { ...GROUPS, vrm: Boolean(state.avatar) },
      speaker: speaker.value,
      intensity: readIntensity(),
      token: token || undefined,
    },
    on: {
      state: (s, detail) => {
        if (session === state.session) onSessionState(s, detail);
      },
      ready: (r, resumed) => session === state.session && onReady(r, resumed),
      frames: (frames, emissionMs) => session === state.session && onFrames(frames, emissionMs),
      done: (d) => {
        if (session !== state.session) return;
        state.done = d;
        player.totalFrames = d.totalFrames;
      },
      status: (st) => {
        if (session === state.session) state.lastStatus = st;
      },
      error: (code, message, fromServer) => session === state.session && reportError(code, message, fromServer),
      pong: (ms) => {
        state.rttMs = ms;
      },
    },
  });
  state.session = session;
  session.open();
}

function setConnection(s, detail) {
  state.connection = s;
  status.setConnection(s, detail);
  updateButtons();
}

function onSessionState(s, detail) {
  setConnection(s, detail);
  if (s === "error" || s === "closed" || s === "disconnected") {
    if (state.capturing) audio.stopCapture();
    // Frames that will never come are not underruns.
    if (s !== "closed" && player.totalFrames === null) player.totalFrames = player.lastReceived + 1;
  }
}

async function onReady(r, resumed) {
  state.ready = r;
  state.layout = state.session.layout;
  face.setNames(r.expression_names);
  if (state.avatar) state.avatar.setBoneNames(r.vrm_bone_names);
  if (resumed) return; // audio, clock and playback simply continue
  const jitter = Math.max(0, Number(ui.jitter.value) || 0);
  state.delayS = (r.latency_ms + jitter) / 1000;
  ui.delay.textContent = `${Math.round(state.delayS * 1000)} ms (latency ${r.latency_ms} + margin ${jitter}; lookahead ${r.latency_frames} frames)`;
  const session = state.session;
  try {
    if (state.mode === "mic") {
      await audio.startMic({ delay: state.delayS, monitor: ui.monitor.checked });
      if (session !== state.session) return;
      if (!session.active) {
        audio.abort(); // the session ended while the microphone was being opened
        return;
      }
    } else {
      audio.startFile(state.fileBuffer, { delay: state.delayS });
      sendWords();
    }
    state.capturing = true;
  } catch (e) {
    if (session !== state.session) return;
    reportError("microphone", `cannot capture audio: ${e.message || e.name}`);
    session.close();
  }
  updateButtons();
}

function onFrames(frames, emissionMs) {
  player.push(frames);
  receivedMeter.mark(frames.length);
  if (emissionMs !== null) {
    state.emissionMs = state.emissionMs === null ? emissionMs : state.emissionMs * 0.8 + emissionMs * 0.2;
  }
}

function disconnect() {
  const s = state.session;
  if (!s) return;
  if (s.state === "connected" && state.capturing) {
    audio.stopCapture(); // the last chunk, then `end` (onStopped)
    setConnection("ending", "stopping capture");
  } else if (s.state === "ending" && !s.endRequested) {
    s.end();
  } else {
    s.close();
    audio.abort();
    state.capturing = false;
  }
}

// ------------------------------------------------------------------ words

function sendWords() {
  const s = state.session;
  const text = ui.words.value;
  if (!s || !text.trim()) return;
  const sr = audio.sampleRate;
  let offset;
  let duration;
  if (state.mode === "file" && state.fileBuffer) {
    offset = 0; // the file starts at stream sample 0
    duration = state.fileBuffer.duration;
  } else {
    offset = s.captured / sr;
    duration = text.trim().split(/\s+/).length * WORD_SECONDS;
  }
  const words = spreadWords(text, duration);
  s.sendWords(wordsMessage(words, offset));
  ui.wordsStatus.textContent = `sent ${words.length} words, ${offset.toFixed(2)}–${(offset + duration).toFixed(2)} s`;
}

// ------------------------------------------------------------------ UI

function updateButtons() {
  const s = state.session;
  const active = Boolean(s && s.active);
  ui.connect.disabled = active || state.connection === "connecting";
  ui.disconnect.disabled = !active && state.connection !== "connecting";
  ui.wordsSend.disabled = !(s && s.state === "connected");
  for (const el of [ui.modeMic, ui.modeFile, ui.format, ui.rotation, ui.url, ui.token, ui.jitter, ui.fileInput]) {
    el.disabled = active;
  }
}

function setFile(file) {
  if (!file) return;
  file.arrayBuffer().then(
    (bytes) => {
      state.file = { name: file.name, bytes };
      ui.fileName.textContent = `${file.name} (${(file.size / 1024).toFixed(0)} KiB)`;
      ui.modeFile.checked = true;
      state.mode = "file";
    },
    (e) => reportError("file_read", `cannot read ${file.name}: ${e.message}`),
  );
}

function bindUi() {
  ui.connect.addEventListener("click", () => {
    connect().catch((e) => {
      reportError("client", e.message || String(e));
      setConnection("error", "client");
    });
  });
  ui.disconnect.addEventListener("click", disconnect);
  $("view-reset").addEventListener("click", () => skeleton.resetCamera());
  ui.fileInput.addEventListener("change", () => setFile(ui.fileInput.files[0]));
  // A file dropped anywhere on the page is taken (and never opened by the browser).
  window.addEventListener("dragover", (e) => {
    e.preventDefault();
    ui.dropZone.classList.add("over");
  });
  window.addEventListener("dragleave", (e) => {
    if (e.relatedTarget === null) ui.dropZone.classList.remove("over");
  });
  window.addEventListener("drop", (e) => {
    e.preventDefault();
    ui.dropZone.classList.remove("over");
    const file = e.dataTransfer && e.dataTransfer.files[0];
    if (file && !(state.session && state.session.active)) setFile(file);
  });
  for (const el of [ui.modeMic, ui.modeFile]) el.addEventListener("change", () => (state.mode = ui.modeFile.checked ? "file" : "mic"));
  ui.monitor.addEventListener("change", () => audio.setMonitor(ui.monitor.checked));
  ui.wordsSend.addEventListener("click", sendWords);

  ui.speaker.addEventListener("change", () => {
    const sp = readSpeaker();
    if (sp.error) return reportError("settings", sp.error);
    if (state.session && state.session.active && sp.value !== undefined) state.session.sendControl({ speaker: sp.value });
  });

  let lastSent = 0;
  let pending = null;
  const sendIntensity = () => {
    pending = null;
    lastSent = performance.now();
    if (state.session && state.session.active) state.session.sendControl({ intensity: readIntensity() });
  };
  ui.intensity.addEventListener("input", () => {
    ui.intensityValue.textContent = readIntensity().toFixed(2);
    if (pending) return;
    const wait = Math.max(0, 100 - (performance.now() - lastSent));
    pending = setTimeout(sendIntensity, wait);
  });
}

// ------------------------------------------------------------------ views

function showView(view) {
  state.view = view === "avatar" && state.avatar ? "avatar" : "skeleton";
  const avatar = state.view === "avatar";
  ui.avatarPane.hidden = !avatar;
  ui.skeletonPane.hidden = avatar;
  ui.tabAvatar.setAttribute("aria-selected", String(avatar));
  ui.tabSkeleton.setAttribute("aria-selected", String(!avatar));
  if (!avatar) skeleton.dirty = true;
}

async function loadAvatar(view, source, name) {
  try {
    const info = await view.load(source, name);
    ui.avatarName.textContent = `${name} (VRM ${info.metaVersion === "0" ? "0.x" : "1.0"})`;
    ui.avatarCredit.hidden = source !== DEFAULT_AVATAR.url;
    if (state.ready) view.setBoneNames(state.ready.vrm_bone_names);
  } catch (e) {
    reportError("avatar", `cannot load ${name}: ${e.message || e}`);
  }
}

/**
 * Loads the avatar modules if they are installed (else keeps the skeleton view and says how),
 * then starts loading the default avatar. `connect` waits for this so that a session started
 * early still asks for the `vrm` group.
 */
async function initAvatar() {
  ui.tabAvatar.addEventListener("click", () => showView("avatar"));
  ui.tabSkeleton.addEventListener("click", () => showView("skeleton"));
  let installed = false;
  try {
    installed = (await fetch("node_modules/three/package.json", { method: "HEAD" })).ok;
  } catch {
    installed = false;
  }
  if (!installed) {
    ui.avatarNote.textContent = ENABLE_AVATAR_NOTE;
    return;
  }
  let view;
  try {
    const { AvatarView } = await import("./avatar.js");
    ui.avatarPane.hidden = false; // sized before the renderer measures it
    view = new AvatarView($("avatar"));
  } catch (e) {
    ui.avatarPane.hidden = true;
    ui.avatarNote.textContent = `${ENABLE_AVATAR_NOTE} (${e.message || e})`;
    return;
  }
  state.avatar = view;
  ui.tabAvatar.disabled = false;
  ui.avatarNote.textContent = "";
  showView("avatar");
  ui.avatarInput.addEventListener("change", () => {
    const file = ui.avatarInput.files[0];
    if (!file) return;
    file.arrayBuffer().then(
      (bytes) => loadAvatar(view, bytes, file.name),
      (e) => reportError("avatar", `cannot read ${file.name}: ${e.message}`),
    );
  });
  Object.defineProperty(window, "__avatarState", { get: () => view.state(), enumerable: true });
  loadAvatar(view, DEFAULT_AVATAR.url, DEFAULT_AVATAR.name);
}

// ------------------------------------------------------------------ render loop

function lerpPositions(a, b, alpha, range) {
  const [from, to] = range;
  const out = new Float32Array(to - from);
  for (let i = 0; i < out.length; i++) {
    const x = a[from + i];
    out[i] = b ? x + (b[from + i] - x) * alpha : x;
  }
  return out;
}

let lastStatusUpdate = 0;
function frame(now) {
  const s = state.session;
  if (s && state.layout) {
    const sample = audio.playbackSample();
    state.clockSample = sample;
    const t = player.tick(sample, s.sent);
    if (t.changed) displayedMeter.mark(1, now);
    if (t.current) {
      const jp = groupRange(state.layout, "joint_positions");
      if (jp) {
        const pos = lerpPositions(t.current.values, t.next ? t.next.values : null, t.alpha, jp);
        const cr = groupRange(state.layout, "contacts");
        const contacts = cr ? t.current.values.subarray(cr[0], cr[1]) : null;
        skeleton.setPose(pos, contacts, `frame ${t.current.index}`);
      }
      if (t.changed) face.update(t.current.values, state.layout);
      const vr = state.avatar ? groupRange(state.layout, "vrm") : null;
      if (vr) state.avatar.setPose(t.current.values, t.next ? t.next.values : null, t.alpha, vr, t.current.index);
    }
  }
  if (state.view === "skeleton") skeleton.render();
  else if (state.avatar) state.avatar.render();
  if (now - lastStatusUpdate > 200) {
    lastStatusUpdate = now;
    status.update(snapshot());
  }
  requestAnimationFrame(frame);
}

// ------------------------------------------------------------------ test surface

function snapshot() {
  const s = state.session;
  return {
    state: state.connection,
    mode: state.mode,
    format: s ? s.start.format : ui.format.value,
    rotation: s ? s.start.rotation : ui.rotation.value,
    sampleRate: s ? s.sampleRate : 0,
    samplesSent: s ? s.sent : 0,
    samplesCaptured: s ? s.captured : 0,
    inputPeak: state.inputPeak,
    audioClock: s && state.clockSample !== null ? state.clockSample / s.sampleRate : null,
    latencyMs: state.ready ? state.ready.latency_ms : null,
    latencyFrames: state.ready ? state.ready.latency_frames : null,
    playbackDelayMs: state.delayS === null ? null : Math.round(state.delayS * 1000),
    emissionMs: state.emissionMs === null ? null : Math.round(state.emissionMs),
    rttMs: state.rttMs === null ? null : Math.round(state.rttMs),
    framesReceived: player.received,
    framesDisplayed: player.displayed,
    framesSkipped: player.skipped,
    lastFrame: player.lastReceived,
    displayedFrame: player.current ? player.current.index : null,
    queueDepth: player.depth,
    underruns: player.underruns,
    fpsReceived: receivedMeter.rate(),
    fpsDisplayed: displayedMeter.rate(),
    totalFrames: state.done ? state.done.totalFrames : null,
    sessionActive: Boolean(s && s.active),
    resumes: s ? s.resumes : 0,
    lastStatus: state.lastStatus ? { ...state.lastStatus } : null,
    lastError: state.lastError ? { ...state.lastError } : null,
    errors: state.errors.map((e) => ({ ...e })),
    jaw: face.jaw,
    view: state.view,
    avatar: state.avatar ? state.avatar.state() : null,
    topExpressions: face.top.map((e) => ({ name: face.names[e.i] || `expr_${String(e.i).padStart(3, "0")}`, value: e.v })),
  };
}

const api = {
  /** A plain copy of every field below. */
  snapshot,
  /** Test hooks (not state): drop the socket without 1000, as a network failure would. */
  debug: Object.freeze({
    dropConnection() {
      const ws = state.session && state.session.ws;
      if (ws && ws.readyState === WebSocket.OPEN) ws.close(4000, "test: simulated drop");
    },
  }),
};
for (const key of Object.keys(snapshot())) {
  Object.defineProperty(api, key, { enumerable: true, get: () => snapshot()[key] });
}
Object.defineProperty(window, "mambatalk", { value: Object.freeze(api), enumerable: true });

// ------------------------------------------------------------------ start

initSettings();
bindUi();
updateButtons();
status.update(snapshot());
requestAnimationFrame(frame);
const avatarInit = initAvatar().catch((e) => reportError("avatar", e.message || String(e)));
