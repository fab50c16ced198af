#!/usr/bin/env python3
"""A reference client of mambatalk-server, written from docs/PROTOCOL.md.

Streams a WAV file (or the microphone) over the websocket protocol, collects the SMPL-X /
FLAME frames the server sends back, and writes them as a BEAT2-layout npz. With --vrma it also
asks the server's HTTP endpoint (POST /v1/generate?format=vrma) for a VRM Animation of the same
WAV, which any VRM avatar can play.

    python3 mambatalk_client.py --url ws://127.0.0.1:8080/v1/stream --wav speech.wav \
        --out motion.npz [--vrma motion.vrma] [--realtime] [--words words.json] [--seed 7]
    python3 mambatalk_client.py --mic 10 --out motion.npz      # needs `pip install sounddevice`

Needs `websockets` and `numpy` (requirements.txt). Prints one JSON summary line on success and
exits 0; on a server error it prints the error and exits 1.
"""

import argparse
import asyncio
import json
import sys
import urllib.request

import numpy as np
import websockets

CHUNK_SECONDS = 0.02  # 20 ms per audio message, as a live microphone client sends
BODY_JOINTS, HAND_JOINTS = 25, 30  # SMPL-X: body + jaw + eyes, then both hands (PROTOCOL §6.1)


def read_wav(path):
    """A PCM16 or float32 WAV -> (interleaved samples as int16 or float32, rate, channels)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise SystemExit(f"{path}: {e.strerror}")
    if data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        raise SystemExit(f"{path}: not a WAV file")
    fmt, samples, pos = None, None, 12
    while pos + 8 <= len(data):
        kind, size = data[pos:pos + 4], int.from_bytes(data[pos + 4:pos + 8], "little")
        body = data[pos + 8:pos + 8 + size]
        if kind == b"fmt ":
            tag, channels = int.from_bytes(body[0:2], "little"), int.from_bytes(body[2:4], "little")
            rate, bits = int.from_bytes(body[4:8], "little"), int.from_bytes(body[14:16], "little")
            if tag == 0xFFFE and len(body) >= 26:  # WAVE_FORMAT_EXTENSIBLE: the sub-format's tag
                tag = int.from_bytes(body[24:26], "little")
            fmt = (tag, channels, rate, bits)
        elif kind == b"data":
            samples = body
        pos += 8 + size + (size & 1)
    if fmt is None or samples is None:
        raise SystemExit(f"{path}: no fmt or data chunk")
    tag, channels, rate, bits = fmt
    if (tag, bits) == (1, 16):
        return np.frombuffer(samples, dtype="<i2"), rate, channels
    if (tag, bits) == (3, 32):
        return np.frombuffer(samples, dtype="<f4"), rate, channels
    raise SystemExit(f"{path}: only 16-bit PCM and 32-bit float WAV are supported")


def record_mic(seconds, rate=16000):
    """`seconds` of mono PCM16 from the default microphone (needs sounddevice)."""
    try:
        import sounddevice  # optional: only the microphone mode needs it
    except ImportError:
        raise SystemExit("--mic needs the sounddevice package: pip install sounddevice")
    audio = sounddevice.rec(int(seconds * rate), samplerate=rate, channels=1, dtype="int16")
    sounddevice.wait()
    return audio.reshape(-1), rate, 1


def start_message(args, samples, rate, channels):
    encoding = "pcm_f32le" if samples.dtype == np.float32 else "pcm_s16le"
    start = {
        "type": "start", "version": 1, "sample_rate": rate, "channels": channels,
        "encoding": encoding, "format": "json", "rotation": "axis_angle",
        "body": True, "hands": True, "face": True, "trans": True, "contacts": True,
    }
    if args.speaker is not None:
        start["speaker"] = args.speaker
    if args.seed is not None:
        start["seed"] = args.seed
    if args.token:
        start["token"] = args.token
    return json.dumps(start)


async def send_audio(ws, samples, rate, channels, realtime):
    step = max(1, int(rate * CHUNK_SECONDS)) * channels
    for i in range(0, len(samples), step):
        await ws.send(samples[i:i + step].tobytes())
        if realtime:
            await asyncio.sleep(CHUNK_SECONDS)
    await ws.send(json.dumps({"type": "end"}))


async def stream(args, samples, rate, channels):
    """Runs one session; returns (frames by index, ready, done)."""
    frames, ready, done = {}, None, None
    async with websockets.connect(args.url, max_size=None) as ws:
        await ws.send(start_message(args, samples, rate, channels))
        ready = json.loads(await ws.recv())
        if ready.get("type") != "ready":
            raise SystemExit(f"server error: {json.dumps(ready)}")
        if args.words:
            with open(args.words, encoding="utf-8") as f:
                await ws.send(json.dumps({"type": "words", "words": json.load(f)}))
        sender = asyncio.create_task(send_audio(ws, samples, rate, channels, args.realtime))
        try:
            async for message in ws:
                if isinstance(message, bytes):
                    raise SystemExit("unexpected binary message (this client asks for JSON)")
                msg = json.loads(message)
                kind = msg.get("type")
                if kind == "frames":
                    for k, frame in enumerate(msg["frames"]):
                        frames[msg["first"] + k] = frame
                elif kind == "done":
                    done = msg
                elif kind == "error":
                    raise SystemExit(f"server error {msg['code']}: {msg['message']}")
                elif kind == "status":
                    break
        finally:
            sender.cancel()
    return frames, ready, done


def write_npz(path, frames):
    """BEAT2 layout: poses [N, 165] axis-angle, expressions [N, 100], trans [N, 3], plus the
    foot contacts [N, 4], neutral betas and the 30 fps rate."""
    order = [frames[i] for i in sorted(frames)]
    poses = np.array([f["body"] + f["hands"] for f in order], dtype=np.float32)
    assert poses.shape[1:] == (3 * (BODY_JOINTS + HAND_JOINTS),)
    np.savez(
        path,
        poses=poses,
        expressions=np.array([f["face"] for f in order], dtype=np.float32),
        trans=np.array([f["trans"] for f in order], dtype=np.float32),
        contacts=np.array([f["contacts"] for f in order], dtype=np.float32),
        betas=np.zeros(300, dtype=np.float32),
        mocap_frame_rate=np.array(30),
    )


def fetch_vrma(args, path):
    """The server's VRM Animation of the WAV (POST /v1/generate?format=vrma)."""
    http = args.url.replace("ws://", "http://", 1).replace("wss://", "https://", 1)
    http = http.rsplit("/v1/stream", 1)[0] + "/v1/generate?format=vrma"
    if args.seed is not None:
        http += f"&seed={args.seed}"
    with open(args.wav, "rb") as f:
        body = f.read()
    request = urllib.request.Request(http, data=body, headers={"Content-Type": "audio/wav"})
    if args.token:
        request.add_header("Authorization", f"Bearer {args.token}")
    with urllib.request.urlopen(request) as response, open(path, "wb") as out:
        out.write(response.read())


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="ws://127.0.0.1:8080/v1/stream")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--wav", help="a 16-bit PCM or 32-bit float WAV (any rate the server takes, mono or stereo)")
    source.add_argument("--mic", type=float, metavar="SECONDS", help="record the microphone first")
    p.add_argument("--out", required=True, help="the npz to write")
    p.add_argument("--vrma", help="also write the server's .vrma of the WAV")
    p.add_argument("--realtime", action="store_true", help="pace the audio as a live microphone")
    p.add_argument("--words", help="a JSON list of {word, start, end} (seconds) to send")
    p.add_argument("--speaker", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--token")
    args = p.parse_args()
    if args.vrma and not args.wav:
        p.error("--vrma needs --wav")
    samples, rate, channels = read_wav(args.wav) if args.wav else record_mic(args.mic)
    frames, ready, done = asyncio.run(stream(args, samples, rate, channels))
    if done is None or len(frames) != done["total_frames"]:
        raise SystemExit(f"incomplete session: {len(frames)} frames, done = {done}")
    write_npz(args.out, frames)
    if args.vrma:
        fetch_vrma(args, args.vrma)
    print(json.dumps({
        "session_id": ready["session_id"], "frames": len(frames),
        "total_samples": done["total_samples"], "latency_ms": ready["latency_ms"],
        "out": args.out, "vrma": args.vrma,
    }))


if __name__ == "__main__":
    main()
