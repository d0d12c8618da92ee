#!/usr/bin/env bash
# Evaluate a trained model on every skeleton of a processed dataset, the way the model card reports it:
# NUM samples x 120 frames per skeleton (STEPS denoising steps of SAMPLER, default the paper's ddpm; SAMPLER=ddim
# for the command's default sampler), skeletons the model was trained on by name,
# the others (held out) from one BVH clip alone (a walk if there is one); then `anytop eval` (paper metrics + body-relative
# figures with floor and ceiling rows) into OUT/eval.json and OUT/eval.txt. A held-out rig's samples are posed on
# the rig they were sampled for (OUT/gen/skeletons/<name>/, the conditions `sample` writes beside the clips; docs/eval.md).
# HELD_FROM=clips gives each held-out rig as the folder of all its clips instead (statistics from all of them).
#
#   scripts/eval-model.sh MODEL DATASET OUT [NUM=10] [STEPS=100] [extra sample flags...]
set -euo pipefail
model=$1 data=$2 out=$3 num=${4:-10} steps=${5:-100}
shift $(( $# < 5 ? $# : 5 ))
bin=${BIN:-target/release/anytop}
rm -rf "$out" && mkdir -p "$out/gen" "$out/tmp"
python3 - "$model" "$data" <<'EOF' > "$out/skeletons.tsv"
import json, os, sys
model, data = sys.argv[1], sys.argv[2]
trained = set(json.load(open(os.path.join(model, "config.json")))["skeletons"])
for s in json.load(open(os.path.join(data, "dataset.json")))["skeletons"]:
    # a held-out rig is given as one of its BVH clips (its statistics come from that clip): a walk if it
    # has one, else its rest pose's file
    sources = [c["source"].split(": ", 1)[-1] for c in s["clips"]]
    walks = [p for p in sources if "walk" in os.path.basename(p).lower()]
    print(s["name"], "seen" if s["name"] in trained else "held-out", (walks or [s["rest_pose"]])[0], sep="\t")
EOF
while IFS=$'\t' read -r name kind rest; do
  if [ "$kind" = seen ]; then skel=$name; else skel=$rest; fi
  if [ "$kind" = held-out ] && [ "${HELD_FROM:-walk}" = clips ]; then
    # HELD_FROM=clips: the held-out rig as a folder of all its clips (statistics from all of them)
    skel="$out/clips/$name" && mkdir -p "$skel"
    python3 - "$data" "$name" <<'EOF' | while read -r f; do ln -sf "$(realpath "$f")" "$skel/"; done
import json, os, sys
for s in json.load(open(os.path.join(sys.argv[1], "dataset.json")))["skeletons"]:
    if s["name"] == sys.argv[2]:
        print("\n".join(sorted({c["source"].split(": ", 1)[-1] for c in s["clips"]} | {s["rest_pose"]})))
EOF
  fi
  rm -rf "$out/tmp" && mkdir -p "$out/tmp"
  "$bin" sample --model "$model" --skeleton "$skel" --frames 120 --num "$num" --steps "$steps" --sampler "${SAMPLER:-ddpm}" --out "$out/tmp" --quiet "$@" >/dev/null
  k=0
  for f in "$out"/tmp/*_sample[0-9][0-9].npy; do
    cp "$f" "$out/gen/${name}_sample$(printf %02d $k).npy"; k=$((k + 1))
  done
  if [ -d "$out/tmp/skeletons" ]; then
    # the rig the samples were made for (its rest pose is that file's, not the dataset's): eval poses them on it
    mkdir -p "$out/gen/skeletons" && mv "$out"/tmp/skeletons/* "$out/gen/skeletons/$name"
  fi
  echo "$name ($kind): $k samples"
done < "$out/skeletons.tsv"
rm -rf "$out/tmp"
"$bin" eval --gt "$data" --gen "$out/gen" --json "$out/eval.json" > "$out/eval.txt"
echo "figures in $out/eval.txt and $out/eval.json"
