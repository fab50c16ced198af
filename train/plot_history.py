#!/usr/bin/env python3
"""Plots the loss curves of a mambatalk-train run.

Usage: plot_history.py RUN_DIR/history.jsonl OUT.png [--title TEXT]

history.jsonl has one line per training step ({"stage", "step", "loss", ...}) and one per
validation ({"stage", "step", "val_loss"}). Draws one panel per stage: the training loss per
step (light), its moving average over an epoch-sized window, and the validation loss.
Needs matplotlib (pip install matplotlib); not used by the tests.
"""

import argparse
import json


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("history")
    ap.add_argument("out")
    ap.add_argument("--title", default="mambatalk-train")
    ap.add_argument("--window", type=int, default=12, help="moving-average window (steps)")
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = {}
    val = {}
    with open(args.history) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            d = json.loads(line)
            stage = d.get("stage")
            if "val_loss" in d:
                val.setdefault(stage, []).append((d["step"] + 1, d["val_loss"]))
            elif "loss" in d:
                train.setdefault(stage, {})[d["step"]] = d["loss"]
    stages = sorted(set(train) | set(val))
    fig, axes = plt.subplots(1, len(stages), figsize=(6 * len(stages), 4), squeeze=False)
    names = {1: "stage 1: VQ-VAEs + global-motion AE", 2: "stage 2: generator"}
    for ax, stage in zip(axes[0], stages):
        steps = sorted(train.get(stage, {}))
        losses = [train[stage][s] for s in steps]
        ax.plot(steps, losses, color="tab:blue", alpha=0.25, linewidth=0.8, label="train (per step)")
        w = max(1, args.window)
        if len(losses) >= w:
            avg = [sum(losses[i - w + 1 : i + 1]) / w for i in range(w - 1, len(losses))]
            ax.plot(steps[w - 1 :], avg, color="tab:blue", linewidth=1.8, label=f"train ({w}-step mean)")
        if stage in val:
            vs, vl = zip(*sorted(val[stage]))
            ax.plot(vs, vl, "o-", color="tab:orange", markersize=3, linewidth=1.2, label="validation (held-out 10 s)")
        ax.set_title(names.get(stage, f"stage {stage}"))
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(args.title)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
