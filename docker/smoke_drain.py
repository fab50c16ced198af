#!/usr/bin/env python3
"""SIGTERM drain check of docker/smoke.sh (needs only the Python standard library and
`websockets`).

Streams a 16 kHz mono float32 WAV to a mambatalk-server at real-time pace and touches MARKER
once AFTER seconds of audio are sent and frames have come back; the caller then stops the
server with SIGTERM. Expects the shutdown of PROTOCOL.md §9 for a session whose client has
not sent `end`: contiguous frames from 0 covering all the audio sent before MARKER, `done`
with `total_frames` equal to the frames received, then `error` `shutting_down`, `status`
`ok: false`, and close code 1001. Exits 0 when all of that held, 1 otherwise.

usage: smoke_drain.py URL WAV MARKER [AFTER]
"""

import asyncio
import json
import pathlib
import struct
import sys
import time

import websockets

CHUNK = 320  # samples: 20 ms at 16 kHz


def wav_f32_16k_mono(path):
    """The data chunk of a float32 16 kHz mono WAV."""
    raw = pathlib.Path(path).read_bytes()
    if raw[:4] != b"RIFF" or raw[8:12] != b"WAVE":
        raise ValueError(f"{path}: not a WAV file")
    fmt, data, i = None, None, 12
    while i + 8 <= len(raw):
        cid, n = raw[i : i + 4], struct.unpack("<I", raw[i + 4 : i + 8])[0]
        if cid == b"fmt ":
            fmt = struct.unpack("<HHIIHH", raw[i + 8 : i + 24])
        elif cid == b"data":
            data = raw[i + 8 : i + 8 + n]
        i += 8 + n + (n & 1)
    if fmt is None or data is None or (fmt[0], fmt[1], fmt[2], fmt[5]) != (3, 1, 16000, 32):
        raise ValueError(f"{path}: must be a float32 16 kHz mono WAV")
    return data


async def session(url, pcm, marker, after):
    st = {"sent": 0, "sent_at_mark": None, "frames": 0, "in_order": True}
    kinds, done, error, status = [], None, None, None
    stop = asyncio.Event()
    async with websockets.connect(url, max_size=None) as ws:
        start = {"type": "start", "version": 1, "sample_rate": 16000,
                 "encoding": "pcm_f32le", "body": False, "hands": False,
                 "face": False, "trans": True}
        await ws.send(json.dumps(start))

        async def sender():
            t0 = time.monotonic()
            for k in range(len(pcm) // (4 * CHUNK)):
                if stop.is_set():
                    return
                await asyncio.sleep(max(0.0, t0 + 0.02 * k - time.monotonic()))
                try:
                    await ws.send(pcm[4 * CHUNK * k : 4 * CHUNK * (k + 1)])
                except websockets.ConnectionClosed:
                    return
                st["sent"] += CHUNK
                if st["sent_at_mark"] is None and st["sent"] >= after * 16000 and st["frames"]:
                    st["sent_at_mark"] = st["sent"]
                    pathlib.Path(marker).touch()

        task = asyncio.create_task(sender())
        async for raw in ws:
            msg = json.loads(raw)
            kinds.append(msg["type"])
            if msg["type"] == "frames":
                st["in_order"] &= msg["first"] == st["frames"]
                st["frames"] = msg["first"] + msg["count"]
            elif msg["type"] == "done":
                done = msg
                stop.set()
            elif msg["type"] == "error":
                error = msg
                stop.set()
            elif msg["type"] == "status":
                status = msg
        stop.set()
        await task
        close_code = ws.close_code
    return st, [k for k in kinds if k != "frames"], done, error, status, close_code


def main():
    url, wav, marker = sys.argv[1:4]
    after = float(sys.argv[4]) if len(sys.argv) > 4 else 3.0
    st, kinds, done, error, status, close_code = asyncio.run(
        session(url, wav_f32_16k_mono(wav), marker, after))
    mark = st["sent_at_mark"]
    checks = [
        ("marker reached (the server was stopped mid-stream)", mark is not None),
        ("frames contiguous from 0", st["in_order"]),
        ("messages end with ready.. done, error, status",
         kinds[:1] == ["ready"] and kinds[-3:] == ["done", "error", "status"]),
        ("done.total_frames equals the frames received",
         done is not None and done["total_frames"] == st["frames"]),
        ("done covers all audio sent before SIGTERM",
         done is not None and mark is not None and done["total_samples"] >= mark),
        ("error code shutting_down", error is not None and error.get("code") == "shutting_down"),
        ("status ok false, reason shutting_down",
         status is not None and not status["ok"] and status["reason"] == "shutting_down"),
        ("close code 1001", close_code == 1001),
    ]
    print(f"drain: audio sent {st['sent'] / 16000:.2f} s (marker at "
          f"{(mark or 0) / 16000:.2f} s), frames {st['frames']}, done {done}, "
          f"messages {kinds}, close {close_code}")
    for name, ok in checks:
        print(f"drain: {'ok  ' if ok else 'BAD '} {name}")
    return 0 if all(ok for _, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
