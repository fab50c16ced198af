// session.js — one streaming session over the websocket (PROTOCOL.md §3, §11).
//
// Sends `start`, then the captured PCM16 audio, `words`, `control`, `ping` and `end`;
// decodes `ready`, JSON and binary frame batches, `done`, `status`, `error` and
// `pong`. After an unexpected close (no `status`, not closed by us with 1000) it
// reconnects with `start.resume` = {session_id, last_frame} within the server's
// resume grace period, re-sends the audio from `ready.received_samples` (the sent audio
// of the last 30 s is kept for that), the words, and `end` if it had been sent.
// It also measures the emission latency: a frame's arrival time minus the time the
// audio sample at its time code was sent.

import {
  ProtocolViolation, checkReadyLayout, controlMessage, decodeBinaryFrames, decodeJsonFrames,
  endMessage, int16ToLeBytes, parseServerText, pingMessage, sameLayout, startMessage,
} from "./protocol.js";

const KEEP_SECONDS = 30; // sent audio kept for a resume
const PING_INTERVAL_MS = 5000;
const END_TIMEOUT_MS = 30000; // after `end`, give up waiting for the server's close
const RETRY_DELAYS_MS = [100, 250, 500, 1000, 2000, 3000];
const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

export class Session {
  /**
   * `url`, `start` (options for protocol.startMessage, without `resume`), and `on`:
   * {state(state, detail), ready(ready, resumed), frames(frames, emissionMs),
   *  done(done), status(status), error(code, message, fromServer), pong(rttMs)}.
   */
  constructor({ url, start, on }) {
    this.url = url;
    this.start = start;
    this.on = on;
    this.sampleRate = start.sampleRate;
    this.state = "disconnected";
    this.ws = null;
    this.readyHere = false; // `ready` received on the current socket
    this.sessionId = null;
    this.layout = null;
    this.limits = null;
    this.latencyMs = null;
    this.nextFrame = 0; // index of the next frame expected
    this.history = []; // [{start, pcm: Int16Array}] in stream order
    this.captured = 0; // sample frames handed to sendAudio
    this.sent = 0; // sample frames sent (on the current connection's audio clock)
    this.sendLog = []; // [{end, t}] send time of each chunk, for emission latency
    this.words = []; // sent `words` messages, re-sent after a resume
    this.control = {}; // latest speaker / intensity sent with `control`
    this.endRequested = false;
    this.endSent = false;
    this.closingByUs = false;
    this.serverError = null;
    this.status = null;
    this.resumes = 0;
    this.attempt = 0;
    this.deadline = null;
    this.timers = { ping: null, retry: null, end: null };
    this.pings = new Map();
    this.pingId = 0;
  }

  setState(state, detail = "") {
    this.state = state;
    this.on.state(state, detail);
  }

  get active() {
    return ["connecting", "connected", "ending", "reconnecting"].includes(this.state);
  }

  open() {
    this.setState("connecting");
    this.connect(false);
  }

  connect(resume) {
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (e) {
      this.fail("bad_url", `cannot open websocket ${this.url}: ${e.message}`);
      return;
    }
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.readyHere = false;
    this.endSent = false;
    ws.onopen = () => {
      if (ws !== this.ws) return;
      const resumeInfo = resume
        ? { sessionId: this.sessionId, lastFrame: this.nextFrame > 0 ? this.nextFrame - 1 : null }
        : undefined;
      ws.send(startMessage({ ...this.start, resume: resumeInfo }));
    };
    ws.onmessage = (e) => {
      if (ws === this.ws) this.receive(e.data);
    };
    ws.onclose = (e) => {
      if (ws === this.ws) this.closed(e);
    };
    ws.onerror = () => {}; // a close event follows
  }

  // ------------------------------------------------------------ receiving

  receive(data) {
    try {
      if (typeof data === "string") this.receiveText(parseServerText(data));
      else {
        if (!this.readyHere) throw new ProtocolViolation("binary message before ready");
        if (this.start.format !== "binary") throw new ProtocolViolation("binary frame batch in a json session");
        this.receiveBatch(decodeBinaryFrames(data));
      }
    } catch (e) {
      if (!(e instanceof ProtocolViolation)) throw e;
      this.on.error("client_protocol", e.message, false);
    }
  }

  receiveText(msg) {
    switch (msg.type) {
      case "ready":
        this.receiveReady(msg);
        break;
      case "frames":
        if (!this.readyHere) throw new ProtocolViolation("frames before ready");
        if (this.start.format !== "json") throw new ProtocolViolation("JSON frames in a binary session");
        this.receiveBatch(decodeJsonFrames(msg));
        break;
      case "done":
        this.on.done({ totalFrames: msg.total_frames, totalSamples: msg.total_samples });
        break;
      case "status":
        this.status = { ok: msg.ok === true, reason: String(msg.reason ?? "") };
        this.on.status(this.status);
        break;
      case "error":
        this.serverError = { code: String(msg.code ?? "unknown"), message: String(msg.message ?? "") };
        this.on.error(this.serverError.code, this.serverError.message, true);
        break;
      case "pong": {
        const sentAt = this.pings.get(msg.id);
        if (sentAt !== undefined) {
          this.pings.delete(msg.id);
          this.on.pong(performance.now() - sentAt);
        }
        break;
      }
      default:
        break; // unknown types are ignored
    }
  }

  receiveReady(r) {
    const resuming = this.sessionId !== null;
    try {
      if (this.readyHere) throw new ProtocolViolation("second ready");
      if (r.version !== 1) throw new ProtocolViolation(`ready.version ${r.version}, expected 1`);
      if (r.quaternion_order !== undefined && r.quaternion_order !== "wxyz") {
        throw new ProtocolViolation(`ready.quaternion_order ${r.quaternion_order}, expected wxyz`);
      }
      if (r.fps !== undefined && r.fps !== 30) throw new ProtocolViolation(`ready.fps ${r.fps}, expected 30`);
      if (r.sample_rate !== this.sampleRate) throw new ProtocolViolation(`ready.sample_rate ${r.sample_rate} ≠ ${this.sampleRate}`);
      if (r.format !== this.start.format) throw new ProtocolViolation(`ready.format ${r.format} ≠ ${this.start.format}`);
      if (r.rotation !== this.start.rotation) throw new ProtocolViolation(`ready.rotation ${r.rotation} ≠ ${this.start.rotation}`);
      if (typeof r.session_id !== "string" || r.session_id === "") throw new ProtocolViolation("ready.session_id missing");
      const layout = checkReadyLayout(r, this.start.groups);
      if (resuming) {
        const expected = this.nextFrame;
        if (r.resumed !== true || r.session_id !== this.sessionId) throw new ProtocolViolation("resume answered by a new session");
        if (r.next_frame !== expected) throw new ProtocolViolation(`ready.next_frame ${r.next_frame}, expected ${expected}`);
        if (!Number.isInteger(r.received_samples) || r.received_samples > this.captured) {
          throw new ProtocolViolation(`ready.received_samples ${r.received_samples} beyond the ${this.captured} samples captured`);
        }
      }
      this.layout = layout;
    } catch (e) {
      if (!(e instanceof ProtocolViolation)) throw e;
      this.fail("client_protocol", e.message);
      return;
    }
    this.readyHere = true;
    this.latencyMs = r.latency_ms;
    this.limits = r.limits || null;
    this.attempt = 0;
    this.deadline = null;
    if (resuming) {
      this.resumes += 1;
      this.sent = r.received_samples;
      this.sendLog = this.sendLog.filter((x) => x.end <= this.sent);
      if (this.control.speaker !== undefined || this.control.intensity !== undefined) {
        this.ws.send(controlMessage(this.control));
      }
      for (const w of this.words) this.ws.send(w);
    } else {
      this.sessionId = r.session_id;
      this.sent = 0;
    }
    this.setState(this.endRequested ? "ending" : "connected", resuming ? `resumed at frame ${r.next_frame}` : "");
    this.on.ready(r, resuming);
    this.flush();
    if (this.endRequested) this.sendEnd();
    clearInterval(this.timers.ping);
    this.timers.ping = setInterval(() => this.ping(), PING_INTERVAL_MS);
  }

  receiveBatch(batch) {
    if (!sameLayout(batch.layout, this.layout)) {
      throw new ProtocolViolation("frame batch layout differs from ready.layout");
    }
    const now = performance.now();
    if (batch.first > this.nextFrame) {
      this.on.error("client_protocol", `frames ${this.nextFrame}–${batch.first - 1} never arrived`, false);
    }
    const frames = [];
    let latencySum = 0;
    let latencyN = 0;
    for (let k = 0; k < batch.count; k++) {
      const index = batch.first + k;
      if (index < this.nextFrame) continue; // already received
      const timeCode = batch.timeCodes[k];
      frames.push({ index, timeCode, values: batch.frames[k], arrival: now });
      const sentAt = this.sentAt(timeCode);
      if (sentAt !== null) {
        latencySum += now - sentAt;
        latencyN += 1;
      }
    }
    if (frames.length === 0) return;
    this.nextFrame = frames[frames.length - 1].index + 1;
    this.on.frames(frames, latencyN > 0 ? latencySum / latencyN : null);
  }

  /** When the chunk holding sample `s` was sent, or null if unknown. */
  sentAt(s) {
    const log = this.sendLog;
    while (log.length > 1 && log[0].end <= s) log.shift();
    return log.length > 0 && log[0].end > s ? log[0].t : null;
  }

  // ------------------------------------------------------------ sending

  get canSend() {
    return this.ws !== null && this.ws.readyState === WebSocket.OPEN && this.readyHere;
  }

  /** Appends 20 ms of captured mono PCM16 to the stream and sends what it can. */
  sendAudio(pcm) {
    if (this.endRequested || pcm.length === 0) return;
    this.history.push({ start: this.captured, pcm });
    this.captured += pcm.length;
    this.flush();
    const keepFrom = Math.min(this.sent, this.captured - KEEP_SECONDS * this.sampleRate);
    while (this.history.length > 0) {
      const c = this.history[0];
      if (c.start + c.pcm.length > keepFrom) break;
      this.history.shift();
    }
  }

  flush() {
    if (!this.canSend || this.endSent) return;
    let i = this.history.length;
    while (i > 0 && this.history[i - 1].start + this.history[i - 1].pcm.length > this.sent) i -= 1;
    if (i === 0 && this.history.length > 0 && this.history[0].start > this.sent) {
      this.fail("resume_audio_lost", `the server needs audio from sample ${this.sent}, which is no longer kept`);
      return;
    }
    for (; i < this.history.length; i++) {
      const c = this.history[i];
      const from = this.sent - c.start;
      const pcm = from > 0 ? c.pcm.subarray(from) : c.pcm;
      this.ws.send(LITTLE_ENDIAN ? pcm.slice().buffer : int16ToLeBytes(pcm));
      this.sent = c.start + c.pcm.length;
      this.sendLog.push({ end: this.sent, t: performance.now() });
    }
  }

  /** Sends a `words` message (kept, and re-sent after a resume). */
  sendWords(text) {
    this.words.push(text);
    if (this.canSend) this.ws.send(text);
  }

  /** Sends `control` ({speaker} and/or {intensity}). */
  sendControl(fields) {
    Object.assign(this.control, fields);
    if (this.canSend) this.ws.send(controlMessage(fields));
  }

  ping() {
    if (!this.canSend) return;
    this.pingId += 1;
    this.pings.set(this.pingId, performance.now());
    if (this.pings.size > 20) this.pings.delete(this.pings.keys().next().value);
    this.ws.send(pingMessage(this.pingId));
  }

  /** No more audio: the server flushes the remaining frames, `done`, `status`, close. */
  end() {
    if (this.endRequested) return;
    this.endRequested = true;
    if (this.state === "connected") this.setState("ending");
    this.sendEnd();
  }

  sendEnd() {
    if (!this.canSend || this.endSent) return;
    this.flush();
    this.ws.send(endMessage());
    this.endSent = true;
    clearTimeout(this.timers.end);
    this.timers.end = setTimeout(() => this.close(), END_TIMEOUT_MS);
  }

  /** Abandons the session (close 1000: the server does not keep it for a resume). */
  close() {
    this.closingByUs = true;
    this.clearTimers();
    if (this.closeSocket("client closed") === "open") return; // `closed` follows
    if (this.active) this.setState("disconnected");
  }

  /**
   * Closes the current socket with 1000 (the session is abandoned). A socket still
   * connecting is detached and closed once open (closing it earlier makes browsers log
   * an error). Returns "open" if a close event will follow, else "none".
   */
  closeSocket(reason) {
    const ws = this.ws;
    if (!ws) return "none";
    if (ws.readyState === WebSocket.OPEN) {
      ws.close(1000, reason);
      return "open";
    }
    if (ws.readyState === WebSocket.CONNECTING) {
      this.ws = null;
      ws.onmessage = null;
      ws.onopen = () => ws.close(1000, reason);
    }
    return "none";
  }

  // ------------------------------------------------------------ closing

  clearTimers() {
    clearInterval(this.timers.ping);
    clearTimeout(this.timers.retry);
    clearTimeout(this.timers.end);
  }

  fail(code, message) {
    this.on.error(code, message, false);
    this.serverError = this.serverError || { code, message };
    this.closingByUs = true;
    this.clearTimers();
    this.closeSocket(code);
    this.setState("error", code);
  }

  closed(e) {
    clearInterval(this.timers.ping);
    clearTimeout(this.timers.end);
    this.readyHere = false;
    if (this.status) {
      this.clearTimers();
      this.setState(this.status.ok ? "closed" : "error", `${this.status.reason}, close ${e.code}`);
    } else if (this.state === "error") {
      // already failed on the client side
    } else if (this.closingByUs) {
      this.setState("disconnected", `close ${e.code}`);
    } else if (this.serverError) {
      this.setState("error", `${this.serverError.code}, close ${e.code}`);
    } else if (this.sessionId !== null) {
      this.scheduleResume(e.code);
    } else {
      this.on.error("connection_failed", `the connection to ${this.url} closed before ready (close code ${e.code})`, false);
      this.setState("error", `close ${e.code}`);
    }
  }

  scheduleResume(code) {
    const now = performance.now();
    const grace = (this.limits?.resume_grace_seconds ?? 30) * 1000;
    if (this.deadline === null) this.deadline = now + grace;
    if (now >= this.deadline) {
      this.on.error("resume_failed", `could not resume the session within ${grace / 1000} s`, false);
      this.setState("error", "resume failed");
      return;
    }
    const delay = RETRY_DELAYS_MS[Math.min(this.attempt, RETRY_DELAYS_MS.length - 1)];
    this.attempt += 1;
    this.setState("reconnecting", `attempt ${this.attempt} after close ${code}`);
    clearTimeout(this.timers.retry);
    this.timers.retry = setTimeout(() => {
      if (this.state === "reconnecting") this.connect(true);
    }, delay);
  }
}
