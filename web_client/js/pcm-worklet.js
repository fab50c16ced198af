// pcm-worklet.js — AudioWorkletProcessor "pcm-capture".
//
// Collects mono float samples at the AudioContext's rate (the node is configured with
// one explicit input channel, so Web Audio down-mixes stereo to the mean of L and R),
// converts every 20 ms chunk to PCM s16le exactly as the Rust crate's `encode_pcm`
// (clamp, × 32767, round half away from zero) and posts it to the main thread as a
// transferred ArrayBuffer: {type: "chunk", pcm, frame} where `frame` is the context
// sample frame of the chunk's first sample.
//
// Control messages (port): {type: "start", from, until} records context frames
// [from, until) (until may be null = forever; missing input counts as silence, so the
// stream stays continuous on the context clock); {type: "stop"} flushes the partial
// chunk and stops. After the last chunk it posts {type: "stopped", frame}.

class PcmCapture extends AudioWorkletProcessor {
  constructor() {
    super();
    this.chunkLen = Math.max(1, Math.round(sampleRate / 50)); // 20 ms
    this.buf = new Int16Array(this.chunkLen);
    this.fill = 0;
    this.chunkFrame = 0;
    this.from = null;
    this.until = null;
    this.port.onmessage = (e) => this.command(e.data);
  }

  command(msg) {
    if (msg.type === "start") {
      this.from = msg.from;
      this.until = msg.until ?? null;
      this.fill = 0;
    } else if (msg.type === "stop") {
      if (this.from !== null) this.finish(currentFrame);
    }
  }

  flush() {
    if (this.fill === 0) return;
    const out = this.buf.slice(0, this.fill);
    // Little-endian on every platform that runs browsers; the main thread re-checks.
    this.port.postMessage({ type: "chunk", pcm: out.buffer, frame: this.chunkFrame }, [out.buffer]);
    this.fill = 0;
  }

  finish(frame) {
    this.flush();
    this.from = null;
    this.until = null;
    this.port.postMessage({ type: "stopped", frame });
  }

  process(inputs) {
    if (this.from === null) return true;
    const input = inputs[0];
    const data = input && input.length > 0 ? input[0] : null;
    const blockStart = currentFrame;
    const n = data ? data.length : 128;
    for (let i = 0; i < n; i++) {
      const frame = blockStart + i;
      if (frame < this.from) continue;
      if (this.until !== null && frame >= this.until) {
        this.finish(frame);
        return true;
      }
      if (this.fill === 0) this.chunkFrame = frame;
      const s = data ? data[i] : 0;
      let v;
      if (s !== s) v = 0; // NaN
      else {
        const c = (s > 1 ? 1 : s < -1 ? -1 : s) * 32767;
        v = c < 0 ? -Math.round(-c) : Math.round(c);
      }
      this.buf[this.fill++] = v;
      if (this.fill === this.chunkLen) this.flush();
    }
    if (this.until !== null && blockStart + n >= this.until) this.finish(this.until);
    return true;
  }
}

registerProcessor("pcm-capture", PcmCapture);
