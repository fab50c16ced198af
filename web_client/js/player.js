// player.js — jitter buffer and audio-clock-driven frame scheduler.
//
// Frames are queued as they arrive (in index order, §3.2). On every animation tick the
// caller passes the audio clock: the stream sample currently being heard (see
// AudioEngine.playbackSample). Every queued frame whose time code is at or before that
// sample is due; the newest due frame is shown. A frame that is due (and exists, i.e.
// its audio was sent) but has not been received yet is an underrun, counted once per
// frame. The next queued frame, if any, is returned for interpolation.

import { frameCount, lastFrameAtOrBefore } from "./protocol.js";

const MAX_QUEUE = 3600; // 2 min at 30 fps: a guard, never reached in a healthy session

export class FramePlayer {
  constructor() {
    this.reset(0);
  }

  reset(sampleRate) {
    this.sampleRate = sampleRate;
    this.queue = [];
    this.current = null;
    this.lastReceived = -1;
    this.received = 0;
    this.displayed = 0; // frames shown on screen
    this.skipped = 0; // frames that became due and were superseded within one tick
    this.underruns = 0;
    this.underrunMark = -1; // highest frame index already counted as an underrun
    this.totalFrames = null; // from `done`
    this.gaps = 0;
  }

  /** Appends decoded frames `{index, timeCode, values}`; returns how many were new. */
  push(frames) {
    let added = 0;
    for (const f of frames) {
      if (f.index <= this.lastReceived) continue; // never duplicate
      if (f.index !== this.lastReceived + 1) this.gaps += 1;
      this.queue.push(f);
      this.lastReceived = f.index;
      this.received += 1;
      added += 1;
    }
    if (this.queue.length > MAX_QUEUE) {
      const drop = this.queue.length - MAX_QUEUE;
      this.queue.splice(0, drop);
      this.skipped += drop;
    }
    return added;
  }

  /** Frames received but not yet shown. */
  get depth() {
    return this.queue.length;
  }

  /**
   * Advances to the audio clock `sample` (null: no clock yet). `samplesSent` bounds the
   * frames that exist. Returns `{current, next, alpha, changed}`.
   */
  tick(sample, samplesSent) {
    if (sample === null || this.sampleRate <= 0) {
      return { current: this.current, next: null, alpha: 0, changed: false };
    }
    let changed = false;
    let popped = 0;
    while (this.queue.length > 0 && this.queue[0].timeCode <= sample) {
      this.current = this.queue.shift();
      popped += 1;
      changed = true;
    }
    if (popped > 0) {
      this.displayed += 1;
      this.skipped += popped - 1;
    }

    const due = lastFrameAtOrBefore(sample, this.sampleRate);
    let exists = frameCount(samplesSent, this.sampleRate) - 1;
    if (this.totalFrames !== null) exists = Math.min(exists, this.totalFrames - 1);
    const missingUpTo = Math.min(due, exists);
    if (missingUpTo > this.lastReceived && missingUpTo > this.underrunMark) {
      this.underruns += missingUpTo - Math.max(this.lastReceived, this.underrunMark);
      this.underrunMark = missingUpTo;
    }

    let next = null;
    let alpha = 0;
    const head = this.queue[0];
    if (this.current && head && head.index === this.current.index + 1) {
      next = head;
      const span = head.timeCode - this.current.timeCode;
      alpha = span > 0 ? Math.min(1, Math.max(0, (sample - this.current.timeCode) / span)) : 0;
    }
    return { current: this.current, next, alpha, changed };
  }
}
