#!/usr/bin/env python3
"""Writes seeded "other voice" variants of a span of the training speaker's WAV, for choosing
checkpoints and decoding settings on material that sounds like other speakers and rooms
without ever looking at the test span or at real other voices.

usage: voice_variants.py WAV START END OUT_DIR

Each variant is 16 kHz mono PCM16, written as OUT_DIR/<name>.wav, the span [START, END) only:

* deep    played at 0.88x speed (pitch and formants 2.2 semitones lower, slower syllables)
* high    played at 1.14x speed (pitch and formants 2.3 semitones higher, faster syllables)
* quiet   at -38 dBFS RMS with a pink noise floor 18 dB below the speech
* room    a seeded synthetic room (exponentially decaying noise, RT60 0.6 s), 40 % wet
* phone   band-limited to 300-3400 Hz with a -6 dB/octave tilt above 1 kHz

The motion-quality figures need only the audio and the generated motion, so every variant
is judged like the other voices (docs/TRAINING.md): jaw_r against its own loudness.
Needs numpy only; every random draw comes from a fixed seed, so the files are reproducible.
"""
import os
import sys
import wave

import numpy as np

RATE = 16000


def read_wav(path):
    """16 kHz PCM16 or float32 WAV, channels averaged."""
    data = open(path, "rb").read()
    if data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        sys.exit(f"{path}: not a WAV file")
    pos, fmt, body = 12, None, None
    while pos + 8 <= len(data):
        cid, size = data[pos : pos + 4], int.from_bytes(data[pos + 4 : pos + 8], "little")
        chunk = data[pos + 8 : pos + 8 + size]
        if cid == b"fmt ":
            fmt = chunk
        elif cid == b"data":
            body = chunk
        pos += 8 + size + (size & 1)
    if fmt is None or body is None:
        sys.exit(f"{path}: no fmt or data chunk")
    tag, channels, rate = int.from_bytes(fmt[0:2], "little"), int.from_bytes(fmt[2:4], "little"), int.from_bytes(fmt[4:8], "little")
    bits = int.from_bytes(fmt[14:16], "little")
    if rate != RATE:
        sys.exit(f"{path}: {rate} Hz, expected {RATE}")
    if tag == 1 and bits == 16:
        x = np.frombuffer(body, dtype="<i2").astype(np.float64) / 32768.0
    elif tag == 3 and bits == 32:
        x = np.frombuffer(body, dtype="<f4").astype(np.float64)
    else:
        sys.exit(f"{path}: format {tag} with {bits} bits, expected PCM16 or float32")
    return x[: len(x) // channels * channels].reshape(-1, channels).mean(axis=1)


def write_wav(path, x):
    pcm = np.clip(np.round(x * 32767.0), -32768, 32767).astype("<i2")
    with wave.open(path, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(RATE)
        w.writeframes(pcm.tobytes())


def speed(x, factor):
    """Plays x `factor` times faster (band-limited interpolation through the spectrum)."""
    n = len(x)
    m = int(round(n / factor))
    spec = np.fft.rfft(x)
    keep = min(len(spec), m // 2 + 1)
    out = np.zeros(m // 2 + 1, dtype=complex)
    out[:keep] = spec[:keep]
    return np.fft.irfft(out, m) * (m / n)


def rms(x):
    return float(np.sqrt(np.mean(x * x)) + 1e-12)


def pink(n, rng):
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.arange(len(spec), dtype=np.float64)
    f[0] = 1.0
    return np.fft.irfft(spec / np.sqrt(f), n)


def fft_filter(x, gain_of_hz):
    spec = np.fft.rfft(x)
    hz = np.fft.rfftfreq(len(x), 1.0 / RATE)
    return np.fft.irfft(spec * gain_of_hz(hz), len(x))


def variants(x, rng):
    level = rms(x)
    out = {}
    out["deep"] = speed(x, 0.88)
    out["high"] = speed(x, 1.14)
    quiet = x * (10 ** (-38 / 20) / level)
    noise = pink(len(x), rng)
    out["quiet"] = quiet + noise * (rms(quiet) * 10 ** (-18 / 20) / rms(noise))
    t = np.arange(int(0.8 * RATE)) / RATE
    rir = rng.standard_normal(len(t)) * np.exp(-6.91 * t / 0.6)
    rir[0] = 0.0
    wet = np.convolve(x, rir)[: len(x)]
    room = 0.6 * x + 0.4 * wet * (level / rms(wet))
    out["room"] = room * (level / rms(room))

    def band(hz):
        g = ((hz >= 300) & (hz <= 3400)).astype(np.float64)
        return g * np.where(hz > 1000, 1000 / np.maximum(hz, 1.0), 1.0)

    phone = fft_filter(x, band)
    out["phone"] = phone * (level / rms(phone))
    return out


def main():
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    wav, start, end, out_dir = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    x = read_wav(wav)[int(start * RATE) : int(end * RATE)]
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(11)
    for name, y in variants(x, rng).items():
        peak = np.max(np.abs(y))
        if peak > 0.99:
            y = y * (0.99 / peak)
        write_wav(os.path.join(out_dir, f"{name}.wav"), y)
        print(f"{name}: {len(y) / RATE:.2f} s, {20 * np.log10(rms(y)):.1f} dBFS")


if __name__ == "__main__":
    main()
