#!/usr/bin/env bash
# Precision on the CPU (docs/performance.md): the network in fp32 and in the precision `auto`
# picks here, beside the published way, in one run; then accuracy in each precision on the
# Middlebury motorcycle pair and on a synthetic driving bag (768x512, real search range).
# Writes benchmarks/results/precision_*. A few minutes on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${HSM_BIN:-.venv/bin}
out=benchmarks/results
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
$bin/hsm_bench model --sizes 640x384 --max-disparity 128 --baseline --backend fast --precision fp32 bf16 \
    --threads 2 --repeats 5 --json "$out/precision_model_640x384.json" | tee "$out/precision_model_640x384.md"
$bin/hsm_make_bag "$work/drive" --frames 4 --size 768x512 --max-disparity 192 --seed 3 > /dev/null
for precision in fp32 bf16; do
  $bin/hsm_eval skimage:motorcycle --precision "$precision" --out "$work/motorcycle_$precision" > /dev/null
  $bin/hsm_eval "$work/drive" --precision "$precision" --out "$work/drive_$precision" > /dev/null
done
$bin/python - "$work" "$out/precision_accuracy.md" <<'PY'
import json, sys
from pathlib import Path
work, target = Path(sys.argv[1]), Path(sys.argv[2])
lines = ["Stage bad-4 % (all pixels with ground truth) by precision, hsm_eval's defaults (the search range is the "
         "input's own hint, else 256 px):", "",
         "| input | range px | stage | fp32 | bf16 | difference (points) |", "|---|---|---|---|---|---|"]
for name in ("motorcycle", "drive"):
    reports = {p: json.loads((work / f"{name}_{p}" / "report.json").read_text()) for p in ("fp32", "bf16")}
    for stage in (1, 2, 3):
        values = [reports[p]["methods"][f"stage {stage}"]["all"]["bad4"] for p in ("fp32", "bf16")]
        lines.append(f"| {name} | {reports['fp32']['max_disparity']:g} | {stage} | {values[0]:.2f} | {values[1]:.2f} "
                     f"| {values[1] - values[0]:+.2f} |")
target.write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
