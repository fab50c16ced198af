#!/usr/bin/env python3
"""Draws docs/motion.png: jaw opening, right-elbow angle and two expression coefficients over
time, generated vs ground truth on a held-out span, and generated on another voice.

usage: plot_motion.py GT.npz START END GENERATED.json VOICE.json VOICE_NAME OUT.png

GENERATED.json / VOICE.json are `mambatalk-train figures --dump DIR` outputs ({"poses":
[[165]...], "expressions": [[100]...]}); START/END (s) select the ground-truth span that
GENERATED.json was made from. Needs numpy and matplotlib (not used by the tests).
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

JAW, R_ELBOW = 22, 19


def series(poses, expr):
    p = np.asarray(poses, dtype=np.float64).reshape(len(poses), 55, 3)
    e = np.asarray(expr, dtype=np.float64)
    return {
        "jaw opening (rad)": np.linalg.norm(p[:, JAW], axis=1),
        "right elbow angle (rad)": np.linalg.norm(p[:, R_ELBOW], axis=1),
        "expression 0": e[:, 0],
        "expression 1": e[:, 1],
    }


def main():
    gt_npz, start, end, gen_json, voice_json, voice_name, out = sys.argv[1:8]
    start, end = float(start), float(end)
    m = np.load(gt_npz, allow_pickle=True)
    a, b = int(round(start * 30)), int(round(end * 30))
    gt = series(m["poses"][a:b], m["expressions"][a:b])
    g = json.load(open(gen_json))
    gen = series(g["poses"], g["expressions"])
    v = json.load(open(voice_json))
    voice = series(v["poses"], v["expressions"])
    keys = list(gt)
    fig, axes = plt.subplots(len(keys), 2, figsize=(15, 9), sharex="col", gridspec_kw={"width_ratios": [1, 2]})
    for r, k in enumerate(keys):
        ax = axes[r, 0]
        t = np.arange(len(gt[k])) / 30 + start
        ax.plot(t, gt[k], color="0.4", lw=1.2, label="ground truth")
        n = min(len(gen[k]), len(t))
        ax.plot(t[:n], gen[k][:n], color="tab:blue", lw=1.2, label="generated")
        ax.set_ylabel(k, fontsize=9)
        ax = axes[r, 1]
        ax.plot(np.arange(len(voice[k])) / 30, voice[k], color="tab:orange", lw=1.0)
    axes[0, 0].set_title("held-out span of 2_scott_0_1_1 (never trained or selected on)", fontsize=10)
    axes[0, 1].set_title(f"another voice, generated: {voice_name}", fontsize=10)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time in the take (s)")
    axes[-1, 1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out, dpi=90)


if __name__ == "__main__":
    main()
