#!/usr/bin/env python3
"""Markdown table of `anytop eval --json` figures per skeleton (the model card's), from the output folder of
scripts/eval-model.sh: OUT/eval.json and OUT/skeletons.tsv (which skeletons were seen in training).

    scripts/model-card-table.py OUT
"""
import json
import os
import sys

out = sys.argv[1]
ev = json.load(open(os.path.join(out, "eval.json")))
kind = {}
for line in open(os.path.join(out, "skeletons.tsv")):
    name, k, _ = line.rstrip("\n").split("\t")
    kind[name] = k
q = ev["quality"]["skeletons"]


def f(v, fmt="{:.1f}"):
    return "-" if v is None else fmt.format(v)


def thirds(row):
    t = row.get("energy_thirds")
    return "-" if t is None else "/".join(f"{e:.2f}" for e in t)


print("| skeleton | | paper coverage % | inter div | cov @ 4 % (floor / drawn / ceiling) | per-clip % (drawn) | energy (by thirds) | peak step (ceiling) | root speed | skating gen / real | jitter gen / real |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
rows = sorted(q, key=lambda n: (kind.get(n) != "held-out", n))
for name in rows:
    s = q[name]
    g, fl, ce, re = s["generated"], s["floor"], s["ceiling"], s["real"]
    dr = s.get("drawn", {})
    paper = ev.get(name, {})
    cov = paper.get("coverage", {}).get("mean")
    inter = paper.get("inter_diversity_dist", {}).get("mean")
    print(
        f"| {name} | {kind.get(name, '?')} | {f(cov, '{:.2f}')} | {f(inter, '{:.3f}')} | "
        f"**{f(g['coverage_rel'])}** ({f(fl['coverage_rel'])} / {f(dr.get('coverage_rel'))} / {f(ce['coverage_rel'])}) | {f(g['per_clip_coverage'])} ({f(dr.get('per_clip_coverage'))}) | "
        f"{f(g['energy'], '{:.2f}')} ({thirds(g)}) | {f(g.get('peak_step'))} ({f(ce.get('peak_step'))}) | {f(g['root_speed_ratio'], '{:.2f}')} | {f(g['skating'], '{:.4f}')} / {f(re['skating'], '{:.4f}')} | "
        f"{f(g.get('jitter'), '{:.2f}')} / {f(re.get('jitter'), '{:.2f}')} |"
    )
fin = ev["quality"]["FINAL"]
g, fl, ce, dr = fin["generated"], fin["floor"], fin["ceiling"], fin.get("drawn", {})
print(f"| **all** | | {f(ev.get('FINAL', {}).get('coverage', {}).get('mean'), '{:.2f}')} | | **{f(g['coverage_rel'])}** ({f(fl['coverage_rel'])} / {f(dr.get('coverage_rel'))} / {f(ce['coverage_rel'])}) | {f(g['per_clip_coverage'])} ({f(dr.get('per_clip_coverage'))}) | {f(g['energy'], '{:.2f}')} ({thirds(g)}) | {f(g.get('peak_step'))} ({f(ce.get('peak_step'))}) | {f(g['root_speed_ratio'], '{:.2f}')} | | {f(g.get('jitter'), '{:.2f}')} |")
