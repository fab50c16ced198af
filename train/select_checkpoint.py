#!/usr/bin/env python3
"""Chooses a stage-2 checkpoint and its decoding settings on the VALIDATION span only, with
the rule docs/TRAINING.md states (the test span and the other voices are never looked at).

usage: select_checkpoint.py TRAIN_BIN RUN_DIR[,RUN_DIR...] WAV TEXTGRID_DIR START END [VARIANTS_DIR]

1. Every saved step (RUN_DIR/steps/step_N.safetensors) of every run with the default sampler
   settings of its config: figures on WAV[START, END) without and with the TextGrid's words,
   and on every VARIANTS_DIR/*.wav (the validation span as other voices and rooms,
   `train/voice_variants.py`; no words).
2. At the best step, a grid of sampler noise x noise period x output smoothing.
3. At the best step and settings, the face latent's spread 1.0..1.5 in steps of 0.1.

Score of one setting: the number of issue-11 targets met: on the span, jaw_r >= 0.25,
frozen <= 0.05, snap <= 0.01, upper_speed in 0.33..0.98, jaw_std >= 0.0068,
expr_std >= 0.225, each without and with words, plus "words no worse" (with-words jaw_r and
expr_std at least the no-words ones minus 0.02 / 0.01); on every variant the same six
targets with the other voices' expr_std >= 0.15. Ties go to the larger
min(jaw_r) + min(expr_std) over all clips. Prints every line and the choice as JSON.
"""
import glob
import json
import os
import re
import subprocess
import sys


def run_figures(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return [json.loads(l) for l in out.splitlines() if l.strip()]


def figures(train, model, wav, tg, start, end, extra, variants):
    cmd = [train, "figures", "--model", model, "--wav", wav, "--start", start, "--end", end, "--textgrids", tg] + extra
    f = {r["words"]: r["figures"] for r in run_figures(cmd)}
    if variants:
        cmd = [train, "figures", "--model", model, "--wav", ",".join(variants)] + extra
        f["variants"] = [r["figures"] for r in run_figures(cmd)]
    else:
        f["variants"] = []
    return f


def targets(x, expr):
    return ((x["jaw_r"] >= 0.25) + (x["frozen"] <= 0.05) + (x["snap"] <= 0.01) + (0.33 <= x["upper_speed"] <= 0.98)
            + (x["jaw_std"] >= 0.0068) + (x["expr_std"] >= expr))


def score(f):
    s = targets(f[False], 0.225) + targets(f[True], 0.225)
    s += f[True]["jaw_r"] >= f[False]["jaw_r"] - 0.02
    s += f[True]["expr_std"] >= f[False]["expr_std"] - 0.01
    clips = [f[False], f[True]] + f["variants"]
    s += sum(targets(v, 0.15) for v in f["variants"])
    tie = min(c["jaw_r"] for c in clips) + min(c["expr_std"] for c in clips)
    return (int(s), tie)


def show(name, f, sc):
    a, b = f[False], f[True]
    var = " ".join(f"{v['jaw_r']:.2f}/{v['expr_std']:.2f}" for v in f["variants"])
    print(f"{name:40} score {sc[0]:2d} tie {sc[1]:.3f} | jaw_r {a['jaw_r']:.3f}/{b['jaw_r']:.3f} frozen {a['frozen']:.3f} snap {a['snap']:.3f} "
          f"speed {a['upper_speed']:.3f} jaw_std {a['jaw_std']:.4f} expr_std {a['expr_std']:.3f}/{b['expr_std']:.3f} | variants jaw_r/expr_std {var}", flush=True)


def main():
    if len(sys.argv) not in (7, 8):
        sys.exit(__doc__)
    train, runs, wav, tg, start, end = sys.argv[1:7]
    variants = sorted(glob.glob(os.path.join(sys.argv[7], "*.wav"))) if len(sys.argv) == 8 else []
    steps = []
    for run in runs.split(","):
        steps += sorted(glob.glob(os.path.join(run, "steps", "step_*.safetensors")), key=lambda p: int(re.findall(r"step_(\d+)", p)[0]))
    best = None
    for m in steps:
        f = figures(train, m, wav, tg, start, end, [], variants)
        sc = score(f)
        show(os.path.join(os.path.basename(os.path.dirname(os.path.dirname(m))), os.path.basename(m)), f, sc)
        if best is None or sc > best[0]:
            best = (sc, m, [])
    model = best[1]
    for noise in ("1.0", "1.5", "2.0"):
        for period in ("8", "12", "16"):
            for smoothing in ("0", "0.3"):
                extra = ["--noise", noise, "--noise-frames", period, "--smoothing", smoothing]
                f = figures(train, model, wav, tg, start, end, extra, variants)
                sc = score(f)
                show(f"noise {noise} period {period} smoothing {smoothing}", f, sc)
                if sc > best[0]:
                    best = (sc, model, extra)
    model, settings = best[1], best[2]
    for spread in ("1.0", "1.1", "1.2", "1.3", "1.4", "1.5"):
        extra = settings + ["--face-spread", spread]
        f = figures(train, model, wav, tg, start, end, extra, variants)
        sc = score(f)
        show(f"face spread {spread}", f, sc)
        if sc > best[0]:
            best = (sc, model, extra)
    print(json.dumps({"model": best[1], "settings": best[2], "score": best[0][0], "tie": best[0][1]}))


if __name__ == "__main__":
    main()
