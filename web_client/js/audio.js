// audio.js — AudioContext, PCM capture worklet, file playback and the delayed monitor.
//
// Everything runs on the AudioContext clock. A capture starts at a known context
// sample frame `frame0`: stream sample s (what the server counts) is the input at
// context frame frame0 + s. Playback of stream sample s (file mode, or the optional mic
// monitor) is scheduled at context time (frame0 + s) / sr + delay, where `delay` is the
// declared latency plus a jitter margin, so frame time codes can be compared with
// `playbackSample()` to show each frame exactly when its audio is heard.

const WORKLET_URL = new URL("./pcm-worklet.js", import.meta.url);
const START_LEAD_S = 0.1; // schedule captures slightly in the future
const MAX_DELAY_S = 20;

export class AudioEngine {
  /** `onChunk(pcm: Int16Array, frame)` per 20 ms; `onStopped(frame)` after the last. */
  constructor({ onChunk, onStopped }) {
    this.onChunk = onChunk;
    this.onStopped = onStopped;
    this.ctx = null;
    this.node = null;
    this.capture = null; // {kind, frame0, delay, ...}
  }

  get sampleRate() {
    return this.ctx ? this.ctx.sampleRate : 0;
  }

  /** Creates (once) and resumes the context; call from a user gesture. */
  async init() {
    if (!this.ctx) {
      let ctx = new AudioContext({ latencyHint: "interactive" });
      if (ctx.sampleRate > 48000 || ctx.sampleRate < 8000) {
        // The protocol accepts 8000..=48000 Hz (§4.1).
        await ctx.close();
        ctx = new AudioContext({ latencyHint: "interactive", sampleRate: 48000 });
      }
      this.ctx = ctx;
      await ctx.audioWorklet.addModule(WORKLET_URL);
      this.node = new AudioWorkletNode(ctx, "pcm-capture", {
        numberOfInputs: 1,
        numberOfOutputs: 1,
        outputChannelCount: [1],
        channelCount: 1,
        channelCountMode: "explicit",
        channelInterpretation: "speakers",
      });
      // The node outputs silence; connecting it keeps it pulled by the graph.
      this.node.connect(ctx.destination);
      this.node.port.onmessage = (e) => this.fromWorklet(e.data);
    }
    if (this.ctx.state !== "running") await this.ctx.resume();
  }

  fromWorklet(msg) {
    if (!this.capture) return;
    if (msg.type === "chunk") this.onChunk(new Int16Array(msg.pcm), msg.frame);
    else if (msg.type === "stopped") {
      const cap = this.capture;
      cap.stoppedAt = msg.frame;
      this.onStopped(msg.frame - cap.frame0);
    }
  }

  /** Decodes a WAV/MP3/… file (ArrayBuffer) to an AudioBuffer at the context rate. */
  decode(arrayBuffer) {
    return this.ctx.decodeAudioData(arrayBuffer.slice(0));
  }

  startFrame() {
    return Math.ceil((this.ctx.currentTime + START_LEAD_S) * this.ctx.sampleRate);
  }

  /** Streams the microphone; its monitor (if on) plays `delay` s late. */
  async startMic({ delay, monitor }) {
    const stream = await navigator.mediaDevices.getUserMedia({
      audio: { channelCount: { ideal: 1 } },
      video: false,
    });
    const ctx = this.ctx;
    const source = ctx.createMediaStreamSource(stream);
    const delayNode = new DelayNode(ctx, { maxDelayTime: MAX_DELAY_S, delayTime: Math.min(delay, MAX_DELAY_S) });
    const gain = new GainNode(ctx, { gain: monitor ? 1 : 0 });
    source.connect(this.node);
    source.connect(delayNode).connect(gain).connect(ctx.destination);
    const frame0 = this.startFrame();
    this.capture = { kind: "mic", frame0, delay, stream, source, delayNode, gain, length: null };
    this.node.port.postMessage({ type: "start", from: frame0, until: null });
    return this.capture;
  }

  /** Streams `buffer` in real time and plays it `delay` s later. */
  startFile(buffer, { delay }) {
    const ctx = this.ctx;
    const frame0 = this.startFrame();
    const t0 = frame0 / ctx.sampleRate;
    const feed = new AudioBufferSourceNode(ctx, { buffer });
    feed.connect(this.node);
    const play = new AudioBufferSourceNode(ctx, { buffer });
    const gain = new GainNode(ctx, { gain: 1 });
    play.connect(gain).connect(ctx.destination);
    feed.start(t0);
    play.start(t0 + delay);
    this.capture = { kind: "file", frame0, delay, feed, play, gain, length: buffer.length };
    this.node.port.postMessage({ type: "start", from: frame0, until: frame0 + buffer.length });
    return this.capture;
  }

  /** Mic monitor on/off (file playback is always audible). */
  setMonitor(on) {
    const cap = this.capture;
    if (cap && cap.kind === "mic") cap.gain.gain.setTargetAtTime(on ? 1 : 0, this.ctx.currentTime, 0.02);
  }

  /**
   * Stops capturing now; what was captured still plays out (its delayed playback is
   * cut where the capture ended), so audio and frames stay in step to the end.
   */
  stopCapture() {
    const cap = this.capture;
    if (!cap || cap.stopping) return;
    cap.stopping = true;
    this.node.port.postMessage({ type: "stop" });
    const endFrame = Math.ceil(this.ctx.currentTime * this.ctx.sampleRate);
    if (cap.kind === "mic") {
      for (const t of cap.stream.getTracks()) t.stop();
      setTimeout(() => cap.source.disconnect(), 0);
    } else {
      try {
        cap.feed.stop();
        cap.play.stop(endFrame / this.ctx.sampleRate + cap.delay);
      } catch {
        /* already stopped */
      }
    }
  }

  /** Silences and drops every node of the current capture at once. */
  abort() {
    const cap = this.capture;
    if (!cap) return;
    if (!cap.stopping) this.node.port.postMessage({ type: "stop" });
    if (cap.kind === "mic") {
      for (const t of cap.stream.getTracks()) t.stop();
      cap.source.disconnect();
      cap.gain.disconnect();
    } else {
      try {
        cap.feed.stop();
        cap.play.stop();
      } catch {
        /* not started */
      }
      cap.gain.disconnect();
    }
    this.capture = null;
  }

  /** The context time being heard now (output latency taken into account). */
  presentedTime() {
    const ctx = this.ctx;
    if (!ctx) return 0;
    let t = ctx.currentTime - (ctx.outputLatency || ctx.baseLatency || 0);
    if (typeof ctx.getOutputTimestamp === "function") {
      const ts = ctx.getOutputTimestamp();
      if (ts && ts.contextTime > 0 && ts.performanceTime > 0) {
        const est = ts.contextTime + (performance.now() - ts.performanceTime) / 1000;
        if (est > 0 && est <= ctx.currentTime + 0.05) t = est;
      }
    }
    return t;
  }

  /**
   * The stream sample being heard now (fractional; negative before playback starts):
   * the audio clock that drives frame display. Null without a capture.
   */
  playbackSample() {
    const cap = this.capture;
    if (!cap) return null;
    const sr = this.ctx.sampleRate;
    return (this.presentedTime() - cap.delay) * sr - cap.frame0;
  }
}
