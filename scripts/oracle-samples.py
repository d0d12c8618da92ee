#!/usr/bin/env python3
"""Oracle samples: what a perfect copy of a rig's training clips scores under the evaluation protocol.

    python3 scripts/oracle-samples.py DATASET RIG MODE OUT [--num 10] [--frames 120] [--seed 1]
    anytop eval --gt DATASET --gen OUT

Writes NUM clips of FRAMES frames, `OUT/<RIG>_sampleNN.npy` (the `.npy` layout of `sample`), cut from the rig's
real clips in DATASET (`anytop preprocess` output):

- `first`: each sample is one real clip, drawn uniformly, from its first frame, its last frame held to the end:
  what a model that reproduced its training crops exactly would give, when, as with crops at their clip positions
  (the reference's recipe), the start of the sample window is where clips start;
- `chain`: each sample is a real clip drawn uniformly followed by clips that can follow it (each drawn
  uniformly among those that start where it ends: the rule of `motion::cycle::continues`, seams within 2.5 of
  the clip's median steps), as `train --chain-clips` trains.

The samples carry the real clips' own features, so `eval` scores them as it scores generated clips; the per-clip
coverage of `first` bounds what a recipe whose samples hold one clip each can reach (docs/eval.md). Needs numpy.
"""
import argparse
import json
import os
import random

import numpy as np

LOOP_SEAM_STEPS = 2.5
LOOP_SEAM_FLOOR = 1e-3
MIN_LOOP_FRAMES = 8


def median_step(a):
    p = a[:, 1:, 0:3]
    steps = np.sort(np.linalg.norm(p[1:] - p[:-1], axis=-1).mean(-1))
    return steps[len(steps) // 2]


def continues(a, b):
    """`to` starts where `from` would go on (channels 0:3 root-relative positions, 9:12 the step to the next frame)."""
    if a.shape[0] < MIN_LOOP_FRAMES or a.shape[1] < 2:
        return False
    v = a[-1, 1:, 9:12].copy()
    v[:, 0] -= a[-1, 0, 9]
    v[:, 2] -= a[-1, 0, 11]
    seam = np.linalg.norm(a[-1, 1:, 0:3] + v - b[0, 1:, 0:3], axis=-1).mean()
    return seam <= LOOP_SEAM_STEPS * median_step(a) + LOOP_SEAM_FLOOR


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("rig")
    ap.add_argument("mode", choices=["first", "chain"])
    ap.add_argument("out")
    ap.add_argument("--num", type=int, default=10)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    manifest = os.path.join(a.dataset, "dataset.json")
    rigs = {s["name"]: s for s in json.load(open(manifest))["skeletons"]}
    if a.rig not in rigs:
        raise SystemExit(f"error: {manifest}: no skeleton '{a.rig}' (it has {', '.join(sorted(rigs))})")
    files = [os.path.join(a.dataset, c["file"]) for c in rigs[a.rig]["clips"]]
    clips = [np.load(f) for f in files]
    after = [[j for j, b in enumerate(clips) if continues(c, b)] for c in clips]
    rng = random.Random(a.seed)
    os.makedirs(a.out, exist_ok=True)
    for k in range(a.num):
        order = [rng.randrange(len(clips))]
        total = len(clips[order[0]])
        while a.mode == "chain" and total < a.frames and after[order[-1]]:
            order.append(rng.choice(after[order[-1]]))
            total += len(clips[order[-1]])
        x = np.concatenate([clips[i] for i in order])[: a.frames]
        x = np.concatenate([x, np.repeat(x[-1:], a.frames - len(x), 0)])
        tmp = os.path.join(a.out, f".{a.rig}_sample{k:02d}.npy")
        np.save(tmp, x.astype(np.float32))
        os.replace(tmp, os.path.join(a.out, f"{a.rig}_sample{k:02d}.npy"))
        print(f"{a.rig}_sample{k:02d}: " + " -> ".join(os.path.basename(files[i])[:-4] for i in order))


if __name__ == "__main__":
    main()
