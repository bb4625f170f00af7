#!/usr/bin/env bash
# The whole chain on built-in synthetic humans, exactly as a user would run it:
#   synth -> render -> pre-labels -> fuse on the surface -> score against ground truth ->
#   preview -> report -> pack -> verify -> train -> eval -> infer
# Usage: tools/demo.sh [OUT_DIR]   (make demo runs it with .venv/bin on PATH)
set -euo pipefail
OUT=${1:-demo_out}
N_SCANS=${DEMO_SCANS:-8}
SIZE=${DEMO_SIZE:-128}          # render side; the paper's 512 works too, only slower
mkdir -p "$OUT"
step() { printf '\n\033[1m== %s\033[0m\n' "$*"; }

step "1/11 synthetic scans ($N_SCANS)"
hcdata synth --out "$OUT/samples" --count "$N_SCANS" --seed 0

step "2/11 render 36 views per scan at ${SIZE}²"
hcdata render "$OUT/samples" --out "$OUT/renders" --size "$SIZE" --workers 2 --strict

step "3/11 pre-labels (hcdata annotate --auto: the garment-aware prior) on 8 views of all three tiers"
LABEL_VIEWS=full_000,full_003,full_006,full_009,upper_000,upper_006,face_000,face_006
ids=$(cd "$OUT/renders" && ls -d */ | tr -d /)
for id in $ids; do
  hcdata annotate --scan "$id" --renders "$OUT/renders" --auto --views "$LABEL_VIEWS" > /dev/null
done

step "4/11 fuse the labelled views on the scan surface: consistent labels for all 36 views"
hcdata labels fuse "$OUT/renders"

step "5/11 score both label sets against the synthetic humans' ground truth"
hcdata labels score "$OUT/renders" --against gt_labels | tee "$OUT/label_scores.txt"

step "6/11 contact sheets -> $OUT/pictures/"
mkdir -p "$OUT/pictures"
for id in $ids; do
  hcdata preview "$OUT/renders/$id" --out "$OUT/pictures/renders_$id.png" > /dev/null
done

step "7/11 dataset report -> $OUT/report/index.html"
hcdata report "$OUT/renders" --out "$OUT/report"

step "8/11 pack (2 scans held out for validation)"
printf '%s\n' $ids | tail -n 2 > "$OUT/val_scans.txt"
hcdata pack "$OUT/renders" --out "$OUT/shards" --val-list "$OUT/val_scans.txt" --quiet

step "9/11 verify"
hcdata verify "$OUT/shards"

step "10/11 train (configs/demo.yaml, tiny model on CPU)"
hcmodel train "$OUT/shards" --config configs/demo.yaml --out "$OUT/runs/demo"

step "11/11 evaluate + infer on a held-out scan"
hcmodel eval "$OUT/shards" --ckpt "$OUT/runs/demo" --out "$OUT/metrics.json" | tee "$OUT/metrics.txt"
val=$(tail -n 1 "$OUT/val_scans.txt")
hcmodel infer --from-renders "$OUT/renders/$val" --views full_000 --ckpt "$OUT/runs/demo" --out "$OUT/infer_$val" > /dev/null

if python -c "import anny, ai_edge_litert" 2>/dev/null; then
  step "extra: hcdata fit on 2 synthetic humans with their bodies removed (Anny; the first build takes ~2 min)"
  hcdata synth --out "$OUT/nobody" --count 2 --seed 7
  rm "$OUT"/nobody/*/body.obj
  hcdata fit "$OUT/nobody"
  hcdata render "$OUT/nobody" --out "$OUT/nobody_renders" --size "$SIZE" --strict
  hcdata annotate --renders "$OUT/nobody_renders" --auto > /dev/null
  hcdata labels score "$OUT/nobody_renders" --against gt_labels | tee "$OUT/fit_label_scores.txt"
fi

printf '\nDone. Pictures: %s/pictures, %s/infer_%s; report: %s/report/index.html; label scores: %s/label_scores.txt; metrics: %s/metrics.txt\n' "$OUT" "$OUT" "$val" "$OUT" "$OUT" "$OUT"
