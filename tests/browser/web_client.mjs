// web_client.mjs — real-browser test of web_client/ (issue 6), driven by
// tests/tests/browser.rs, which starts the servers and writes the PCM16 WAV.
//
//   node tests/browser/web_client.mjs --url http://127.0.0.1:PORT/ --wav speech.wav \
//     [--auth-url http://127.0.0.1:PORT2/] [--screenshot page.png] [--chromium /usr/bin/chromium]
//     [--avatar [--avatar-screenshot avatar.png]]
//
// `--url`: a server without a token; `--auth-url`: a server that requires a bearer token
// (the page connects without one, then with a wrong one, and must show the server's
// `unauthorized` error in words). `--avatar`: web_client/node_modules is installed, so the
// page must show the avatar view (Godette) and move its mouth (`aa`) and arms (normalized
// bone rotations, from `window.__avatarState`) with the speech, on a canvas that is not
// blank. Debian's chromium runs headless with a fake microphone
// that plays `--wav` (PCM16). Every check that fails is printed as `FAIL: ...`; the
// last line is `RESULT {json}`; the exit status is 0 only if every check passed.
// Uses only playwright-core (no browser download) and node's standard library.

import { mkdtemp, rm, writeFile } from "node:fs/promises";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { parseArgs } from "node:util";
import { inflateSync } from "node:zlib";

import { chromium } from "playwright-core";

const { values: opts } = parseArgs({
  options: {
    url: { type: "string" },
    "auth-url": { type: "string" },
    wav: { type: "string" },
    screenshot: { type: "string" },
    avatar: { type: "boolean", default: false },
    "avatar-screenshot": { type: "string" },
    chromium: { type: "string", default: "/usr/bin/chromium" },
    "stream-seconds": { type: "string", default: "4" },
    "timeout-seconds": { type: "string", default: "100" },
  },
});
if (!opts.url || !opts.wav) {
  console.error("usage: node web_client.mjs --url HTTP_URL --wav PCM16.wav [--auth-url HTTP_URL] [--screenshot OUT.png]");
  process.exit(2);
}

const STEP_TIMEOUT_MS = 30_000;
const t0 = Date.now();
const failures = [];
const result = { checks: 0, failures, consoleErrors: [], pageErrors: [] };

const log = (...a) => console.log(`[${((Date.now() - t0) / 1000).toFixed(1)} s]`, ...a);

/** Records a check; a failed one is printed and fails the run at the end. */
function check(ok, what, detail) {
  result.checks += 1;
  if (ok) log(`ok: ${what}`);
  else {
    const line = detail === undefined ? what : `${what} (${typeof detail === "string" ? detail : JSON.stringify(detail)})`;
    failures.push(line);
    console.log(`FAIL: ${line}`);
  }
  return ok;
}

// ------------------------------------------------------------------ PNG pixels

/** Decodes an 8-bit, non-interlaced RGB or RGBA PNG (what Chromium writes) to RGBA. */
function decodePng(buf) {
  if (buf.readUInt32BE(0) !== 0x89504e47) throw new Error("not a PNG");
  let pos = 8;
  let width = 0;
  let height = 0;
  let channels = 0;
  const idat = [];
  while (pos < buf.length) {
    const len = buf.readUInt32BE(pos);
    const type = buf.toString("latin1", pos + 4, pos + 8);
    const data = buf.subarray(pos + 8, pos + 8 + len);
    if (type === "IHDR") {
      width = data.readUInt32BE(0);
      height = data.readUInt32BE(4);
      const depth = data[8];
      const color = data[9];
      if (depth !== 8 || (color !== 2 && color !== 6) || data[12] !== 0) {
        throw new Error(`unsupported PNG (depth ${depth}, color type ${color}, interlace ${data[12]})`);
      }
      channels = color === 6 ? 4 : 3;
    } else if (type === "IDAT") idat.push(data);
    else if (type === "IEND") break;
    pos += 12 + len;
  }
  const raw = inflateSync(Buffer.concat(idat));
  const stride = width * channels;
  const px = new Uint8Array(width * height * 4);
  let prev = new Uint8Array(stride);
  for (let y = 0; y < height; y++) {
    const filter = raw[y * (stride + 1)];
    const line = raw.subarray(y * (stride + 1) + 1, (y + 1) * (stride + 1));
    const cur = new Uint8Array(stride);
    for (let i = 0; i < stride; i++) {
      const a = i >= channels ? cur[i - channels] : 0;
      const b = prev[i];
      const c = i >= channels ? prev[i - channels] : 0;
      let v = line[i];
      if (filter === 1) v += a;
      else if (filter === 2) v += b;
      else if (filter === 3) v += (a + b) >> 1;
      else if (filter === 4) {
        const p = a + b - c;
        const pa = Math.abs(p - a);
        const pb = Math.abs(p - b);
        const pc = Math.abs(p - c);
        v += pa <= pb && pa <= pc ? a : pb <= pc ? b : c;
      }
      cur[i] = v & 0xff;
    }
    for (let x = 0; x < width; x++) {
      const o = (y * width + x) * 4;
      px[o] = cur[x * channels];
      px[o + 1] = cur[x * channels + 1];
      px[o + 2] = cur[x * channels + 2];
      px[o + 3] = channels === 4 ? cur[x * channels + 3] : 255;
    }
    prev = cur;
  }
  return { width, height, px };
}

/** Pixels that differ between two same-sized images, ignoring rows above `skipTop`. */
function changedPixels(a, b, skipTop) {
  if (a.width !== b.width || a.height !== b.height) return { changed: -1, total: 0 };
  let changed = 0;
  let total = 0;
  for (let y = skipTop; y < a.height; y++) {
    for (let x = 0; x < a.width; x++) {
      const o = (y * a.width + x) * 4;
      total += 1;
      if (a.px[o] !== b.px[o] || a.px[o + 1] !== b.px[o + 1] || a.px[o + 2] !== b.px[o + 2]) changed += 1;
    }
  }
  return { changed, total };
}

// ------------------------------------------------------------------ page helpers

const snapshot = (page) => page.evaluate(() => window.mambatalk.snapshot());

/** Polls `window.mambatalk.snapshot()` until `pred(s)` holds; returns the last snapshot. */
async function waitSnapshot(page, what, pred, timeoutMs = STEP_TIMEOUT_MS) {
  const end = Date.now() + timeoutMs;
  let s = await snapshot(page);
  while (!pred(s)) {
    if (Date.now() > end) {
      check(false, `timed out waiting for: ${what}`, {
        state: s.state, framesReceived: s.framesReceived, framesDisplayed: s.framesDisplayed,
        samplesSent: s.samplesSent, lastError: s.lastError,
      });
      return null;
    }
    await page.waitForTimeout(100);
    s = await snapshot(page);
  }
  return s;
}

/** The error banner: {visible, text, code}. */
const errorBanner = (page) =>
  page.evaluate(() => {
    const box = document.getElementById("error");
    return { visible: !box.hidden && box.offsetParent !== null, text: document.getElementById("error-text").textContent, code: box.dataset.code ?? null };
  });

/** Pixels of an image that differ from its top-left pixel (the clear colour) by more than 24. */
function nonBackgroundPixels(img) {
  const [r, g, b] = img.px;
  let n = 0;
  for (let o = 0; o < img.px.length; o += 4) {
    if (Math.abs(img.px[o] - r) + Math.abs(img.px[o + 1] - g) + Math.abs(img.px[o + 2] - b) > 24) n += 1;
  }
  return n;
}

/** The angle in degrees between two unit quaternions [x, y, z, w]. */
function quatAngle(a, b) {
  const d = Math.abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]);
  return (2 * Math.acos(Math.min(1, d)) * 180) / Math.PI;
}

// ------------------------------------------------------------------ the scenarios

/** The avatar view while speech plays: mouth, arms, pixels (and the avatar screenshot). */
async function avatarChecks(page) {
  const first = await page.evaluate(() => window.__avatarState ?? null);
  if (!check(first !== null && first.loaded, "the avatar view loaded an avatar", first)) return;
  check(first.name === "Godette" && first.metaVersion === "0" && first.hasAa, "the default avatar is Godette (VRM 0.x) with an `aa` expression", first);
  const tab = await page.evaluate(() => ({ visible: !document.getElementById("avatar-pane").hidden, credit: document.getElementById("avatar-credit").textContent }));
  check(/Godette by SirRichard94 \(CC BY 3\.0\)/.test(tab.credit) && /Lyuma/.test(tab.credit), "the page shows Godette's credit line", tab.credit);
  // Sample the avatar for 3 s while the speech plays.
  const samples = [];
  for (let i = 0; i < 30; i++) {
    samples.push(await page.evaluate(() => window.__avatarState));
    await page.waitForTimeout(100);
  }
  const aa = samples.map((x) => x.aa);
  const aaRange = Math.max(...aa) - Math.min(...aa);
  const armMoves = {};
  for (const bone of ["rightUpperArm", "rightLowerArm"]) {
    const qs = samples.map((x) => x.bones[bone]).filter(Boolean);
    let most = 0;
    for (const q of qs) most = Math.max(most, quatAngle(qs[0], q));
    armMoves[bone] = most;
  }
  const applied = samples[samples.length - 1].framesApplied - samples[0].framesApplied;
  result.avatar = { aaMin: Math.min(...aa), aaMax: Math.max(...aa), armMovesDegrees: armMoves, framesApplied: applied };
  check(applied > 0, "the avatar is driven by the frames", applied);
  check(aaRange > 0.05, "the avatar's mouth (`aa`) opens and closes with the speech", result.avatar);
  check(armMoves.rightUpperArm > 1 || armMoves.rightLowerArm > 1, "the avatar's right arm moves (> 1° within 3 s)", armMoves);
  const canvas = page.locator("#avatar");
  const shotA = decodePng(await canvas.screenshot());
  await page.waitForTimeout(700);
  const shotB = decodePng(await canvas.screenshot());
  const filled = nonBackgroundPixels(shotA);
  const diff = changedPixels(shotA, shotB, 0);
  result.avatar.filledPixels = filled;
  result.avatar.changedPixels = diff.changed;
  check(filled > 0.02 * shotA.width * shotA.height, "the avatar canvas is not blank (> 2% of its pixels drawn)", { filled, total: shotA.width * shotA.height });
  check(diff.changed >= 20, "the avatar canvas changes while speech plays", diff);
  if (opts["avatar-screenshot"]) {
    await page.mouse.move(1, 1);
    const png = await page.screenshot({ fullPage: false });
    await writeFile(opts["avatar-screenshot"], png);
    log(`avatar screenshot written (${png.length} bytes)`);
  }
}


/** Streams the fake microphone (the BEAT2 speech) and checks frames, animation, readouts. */
async function micSession(context) {
  const page = await context.newPage();
  await page.goto(opts.url, { waitUntil: "load" });
  await page.waitForFunction(() => window.mambatalk !== undefined, null, { timeout: STEP_TIMEOUT_MS });
  const before = await snapshot(page);
  check(before.state === "disconnected" && before.framesReceived === 0, "page loaded, disconnected, no frames", before.state);
  await page.check("#mode-mic");
  check((await snapshot(page)).mode === "mic", "microphone mode selected");
  await page.click("#connect");

  const connected = await waitSnapshot(page, "connected and frames received", (s) => s.state === "connected" && s.framesReceived >= 15);
  if (!connected) return page;
  check(connected.mode === "mic", "streaming from the microphone");
  check(connected.sampleRate >= 8000 && connected.sampleRate <= 48000, "capture rate in 8000..=48000 Hz", connected.sampleRate);
  check(connected.latencyMs !== null && connected.latencyMs > 0, "ready declared a latency", connected.latencyMs);

  const streamMs = Math.max(2, Number(opts["stream-seconds"])) * 1000;
  const warm = await waitSnapshot(page, "frames displayed in step with the audio", (s) => s.displayedFrame !== null && s.displayedFrame >= 30 && s.audioClock > 1.5, 2 * STEP_TIMEOUT_MS);
  if (!warm) return page;

  if (opts.avatar) {
    const v = await snapshot(page);
    check(v.view === "avatar" && v.avatar !== null, "the avatar tab is shown by default", { view: v.view, avatar: v.avatar });
  }
  await page.click("#tab-skeleton");
  check((await snapshot(page)).view === "skeleton", "the skeleton tab shows the skeleton view");

  // Two screenshots of the skeleton canvas, 1 s apart: the avatar moves. A heavily loaded
  // machine can starve the renderer for a while, so up to 5 pairs are taken.
  const canvas = page.locator("#skeleton");
  const dpr = await page.evaluate(() => window.devicePixelRatio || 1);
  const attempts = [];
  for (let attempt = 1; attempt <= 5; attempt++) {
    // Re-centre the camera on the current pose (random weights let the body drift away).
    await page.click("#view-reset");
    await page.waitForTimeout(200);
    const shotA = await canvas.screenshot();
    const a = await snapshot(page);
    await page.waitForTimeout(1000);
    const shotB = await canvas.screenshot();
    const b = await snapshot(page);
    // The top 32 px hold the "frame N" label, which changes even if the skeleton does not.
    const diff = changedPixels(decodePng(shotA), decodePng(shotB), Math.ceil(32 * dpr));
    attempts.push({ changed: diff.changed, total: diff.total, from: a.displayedFrame, to: b.displayedFrame });
    if (diff.changed >= 20 && b.displayedFrame > a.displayedFrame) break;
  }
  const last = attempts[attempts.length - 1];
  result.canvasAttempts = attempts;
  result.canvasChangedPixels = last.changed;
  check(last.to > last.from, "the displayed frame advanced between the screenshots", attempts);
  check(last.changed >= 20, "the skeleton canvas changed between two screenshots 1 s apart", attempts);
  if (last.to - last.from < 15) log(`note: only ${last.to - last.from} frames shown in 1 s (a loaded machine?)`);

  // Keep streaming a little, then check the readouts.
  const mid = await waitSnapshot(page, `${streamMs / 1000} s of audio sent`, (s) => s.samplesSent >= (streamMs / 1000) * s.sampleRate, streamMs + STEP_TIMEOUT_MS);
  if (!mid) return page;
  check(mid.inputPeak > 0.01, "the microphone delivers sound (the BEAT2 speech), not silence", mid.inputPeak);
  check(mid.samplesCaptured >= mid.samplesSent && mid.samplesSent > 0, "captured audio is sent", { captured: mid.samplesCaptured, sent: mid.samplesSent });
  // 30 frames per second of audio sent, less the lookahead; a third of that leaves room for
  // a loaded machine (the exact count is checked at the end, against `done`).
  const dueFrames = Math.floor((mid.samplesSent / mid.sampleRate) * 30) - mid.latencyFrames;
  check(mid.framesReceived >= 30 && mid.framesReceived >= dueFrames / 3, "frames arrive along with the audio sent", { received: mid.framesReceived, due: dueFrames });
  check(mid.framesDisplayed > 0 && mid.displayedFrame !== null, "frames are displayed", { displayed: mid.framesDisplayed, skipped: mid.framesSkipped });
  await page.waitForTimeout(300); // the status panel refreshes every 200 ms
  const latency = await page.evaluate(() => {
    const el = document.getElementById("status-emission");
    return { text: el.textContent, value: el.dataset.value, declared: document.getElementById("status-latency").dataset.value };
  });
  result.emissionLatency = latency;
  const ms = Number(latency.value);
  check(latency.value !== "" && Number.isFinite(ms) && ms >= 0 && ms < 10_000, "the emission latency readout is a number of ms", latency);
  check(/^\d+ ms$/.test(latency.text.trim()), "the emission latency reads 'N ms'", latency.text);
  check(Number.isFinite(Number(latency.declared)) && latency.declared !== "", "the declared latency readout is a number", latency.declared);
  const fpsText = await page.textContent("#status-fps");
  check(/^\d+(\.\d)? received \/ \d+(\.\d)? displayed$/.test(fpsText.trim()), "the fps readout shows numbers", fpsText);
  if (opts.avatar) {
    await page.click("#tab-avatar");
    await avatarChecks(page);
    await page.click("#tab-skeleton");
  }
  result.mic = { framesReceived: mid.framesReceived, framesDisplayed: mid.framesDisplayed, underruns: mid.underruns, sampleRate: mid.sampleRate, latencyMs: mid.latencyMs, emissionMs: mid.emissionMs, inputPeak: mid.inputPeak };

  if (opts.screenshot) {
    await page.click("#view-reset");
    await page.mouse.move(1, 1); // no hover highlight on the button
    await page.waitForTimeout(300);
    const png = await page.screenshot({ fullPage: false });
    await writeFile(opts.screenshot, png);
    log(`page screenshot written (${png.length} bytes)`);
  }

  // Disconnect: the capture stops, `end` flushes the last frames, the session completes.
  await page.click("#disconnect");
  const closed = await waitSnapshot(page, "the session completed after Disconnect", (s) => s.state === "closed" || s.state === "error");
  if (closed) {
    check(closed.state === "closed" && closed.lastStatus && closed.lastStatus.ok, "Disconnect completes the session (status ok)", { state: closed.state, lastStatus: closed.lastStatus, lastError: closed.lastError });
    check(closed.totalFrames !== null && closed.framesReceived === closed.totalFrames, "every frame announced by done was received", { received: closed.framesReceived, total: closed.totalFrames });
    check(closed.errors.length === 0, "no error during the session", closed.errors);
    check(!(await errorBanner(page)).visible, "no error banner after a good session");
  }
  return page;
}

/** Connects to the server that requires a token: without one, then with a wrong one. */
async function authErrors(context) {
  const page = await context.newPage();
  await page.goto(opts["auth-url"], { waitUntil: "load" });
  await page.waitForFunction(() => window.mambatalk !== undefined, null, { timeout: STEP_TIMEOUT_MS });
  result.auth = [];
  for (const [token, words] of [["", "missing token"], ["not-the-token", "invalid token"]]) {
    await page.fill("#settings-token", token);
    await page.click("#connect");
    const s = await waitSnapshot(page, `the server's error (token '${token}')`, (x) => x.state === "error" || x.state === "closed");
    if (!s) continue;
    await page.waitForSelector("#error:not([hidden])", { timeout: STEP_TIMEOUT_MS }).catch(() => {});
    const banner = await errorBanner(page);
    const conn = await page.evaluate(() => {
      const el = document.getElementById("status-connection");
      return { state: el.dataset.state, text: el.textContent };
    });
    result.auth.push({ token, banner, connection: conn, lastError: s.lastError });
    check(s.state === "error", `the session failed (token '${token}')`, s.state);
    check(s.lastError !== null && s.lastError.code === "unauthorized" && s.lastError.fromServer, `the error came from the server as 'unauthorized' (token '${token}')`, s.lastError);
    check(banner.visible, `the error banner is visible (token '${token}')`, banner);
    check(banner.code === "unauthorized" && banner.text.includes("unauthorized") && banner.text.includes(words), `the banner says '${words}' in words (token '${token}')`, banner.text);
    check(conn.state === "error" && /failed/.test(conn.text), `the connection status says failed (token '${token}')`, conn);
    check(s.framesReceived === 0, `no frames without a valid token (token '${token}')`, s.framesReceived);
  }
  return page;
}

// ------------------------------------------------------------------ main

async function main() {
  const profile = await mkdtemp(join(tmpdir(), "mambatalk-chromium-"));
  let context = null;
  const watchdog = setTimeout(() => {
    console.log(`FAIL: the browser test did not finish within ${opts["timeout-seconds"]} s`);
    process.exit(1);
  }, Number(opts["timeout-seconds"]) * 1000);
  try {
    context = await chromium.launchPersistentContext(profile, {
      executablePath: opts.chromium,
      headless: true,
      chromiumSandbox: false,
      viewport: { width: 1100, height: 760 },
      deviceScaleFactor: 1,
      timeout: STEP_TIMEOUT_MS,
      args: [
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--use-fake-ui-for-media-stream",
        "--use-fake-device-for-media-stream",
        `--use-file-for-fake-audio-capture=${opts.wav}`,
        "--autoplay-policy=no-user-gesture-required",
      ],
    });
    log(`chromium ${context.browser()?.version() ?? ""} started`);
    context.setDefaultTimeout(STEP_TIMEOUT_MS);
    context.on("console", (msg) => {
      if (msg.type() === "error") {
        const loc = msg.location();
        result.consoleErrors.push(`${msg.text()} (${loc.url}:${loc.lineNumber})`);
      }
    });
    context.on("page", (page) => page.on("pageerror", (e) => result.pageErrors.push(String(e.stack || e))));
    for (const p of context.pages()) await p.close(); // the persistent context's blank page

    const mic = await micSession(context);
    await mic.close();
    if (opts["auth-url"]) {
      const auth = await authErrors(context);
      await auth.close();
    }
    check(result.consoleErrors.length === 0, "no console errors", result.consoleErrors);
    check(result.pageErrors.length === 0, "no uncaught page errors", result.pageErrors);
  } catch (e) {
    failures.push(`exception: ${e.stack || e}`);
    console.log(`FAIL: exception: ${e.stack || e}`);
  } finally {
    clearTimeout(watchdog);
    if (context) await context.close().catch(() => {});
    await rm(profile, { recursive: true, force: true }).catch(() => {});
  }
  result.seconds = (Date.now() - t0) / 1000;
  result.ok = failures.length === 0;
  console.log(`RESULT ${JSON.stringify(result)}`);
  process.exitCode = result.ok ? 0 : 1;
}

await main();
