// status.js — the live status panel, the error banner and a sliding-window rate meter.

/** Counts events over the last `windowMs` and reports a per-second rate. */
export class RateMeter {
  constructor(windowMs = 1000) {
    this.windowMs = windowMs;
    this.events = []; // [time, count]
  }

  mark(count = 1, now = performance.now()) {
    if (count > 0) this.events.push([now, count]);
    this.trim(now);
  }

  trim(now) {
    while (this.events.length > 0 && this.events[0][0] < now - this.windowMs) this.events.shift();
  }

  rate(now = performance.now()) {
    this.trim(now);
    let n = 0;
    for (const [, c] of this.events) n += c;
    return (n * 1000) / this.windowMs;
  }

  reset() {
    this.events = [];
  }
}

const STATE_TEXT = {
  disconnected: "disconnected",
  connecting: "connecting…",
  connected: "connected, streaming",
  ending: "ending (flushing frames)",
  reconnecting: "reconnecting…",
  closed: "closed (session completed)",
  error: "failed",
};

export class StatusPanel {
  constructor(doc) {
    const $ = (id) => doc.getElementById(id);
    this.el = {
      connection: $("status-connection"),
      latency: $("status-latency"),
      emission: $("status-emission"),
      fps: $("status-fps"),
      queue: $("status-queue"),
      underruns: $("status-underruns"),
      frames: $("status-frames"),
      rtt: $("status-rtt"),
      audio: $("status-audio"),
      session: $("status-session"),
    };
    this.errorBox = $("error");
    this.errorText = $("error-text");
    $("error-dismiss").addEventListener("click", () => this.hideError());
  }

  setConnection(state, detail) {
    const el = this.el.connection;
    el.dataset.state = state;
    el.textContent = (STATE_TEXT[state] || state) + (detail ? ` — ${detail}` : "");
  }

  /** `s`: a snapshot of the page state (see main.js). */
  update(s) {
    const ms = (v) => (v === null || v === undefined ? "–" : `${Math.round(v)} ms`);
    this.el.latency.textContent = s.latencyMs === null ? "–" : `${s.latencyMs} ms`;
    this.el.latency.dataset.value = s.latencyMs ?? "";
    this.el.emission.textContent = ms(s.emissionMs);
    this.el.emission.dataset.value = s.emissionMs === null ? "" : String(Math.round(s.emissionMs));
    this.el.fps.textContent = `${s.fpsReceived.toFixed(1)} received / ${s.fpsDisplayed.toFixed(1)} displayed`;
    this.el.queue.textContent = `${s.queueDepth} frames`;
    this.el.queue.dataset.value = String(s.queueDepth);
    this.el.underruns.textContent = String(s.underruns);
    this.el.underruns.dataset.value = String(s.underruns);
    this.el.frames.textContent = `${s.framesReceived} received, ${s.framesDisplayed} displayed` +
      (s.totalFrames !== null ? ` of ${s.totalFrames}` : "");
    this.el.rtt.textContent = ms(s.rttMs);
    const level = s.inputPeak > 0 ? `, peak ${Math.round(20 * Math.log10(s.inputPeak))} dBFS` : "";
    this.el.audio.textContent = s.sampleRate
      ? `${(s.samplesSent / s.sampleRate).toFixed(2)} s sent at ${s.sampleRate} Hz${level}`
      : "–";
    this.el.session.textContent = s.sessionActive
      ? `active${s.resumes > 0 ? `, resumed ${s.resumes}×` : ""}`
      : "none";
  }

  showError(code, message) {
    this.errorText.textContent = `${code}: ${message}`;
    this.errorBox.dataset.code = code;
    this.errorBox.hidden = false;
  }

  hideError() {
    this.errorBox.hidden = true;
    this.errorText.textContent = "";
    delete this.errorBox.dataset.code;
  }
}
