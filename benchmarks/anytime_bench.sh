#!/usr/bin/env bash
# The anytime profile (docs/performance.md): hsm_node's `disparity` error against the deadline at
# 1280x720 with the node's default search range, for fixed F, H, Q and the default scale_policy
# auto, and the figure docs/anytime_profile.png. Writes benchmarks/results/anytime_*.
# About 35 minutes on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bench=${HSM_BENCH:-.venv/bin/hsm_bench}
out=benchmarks/results
mkdir -p "$out"
lscpu > "$out/anytime_lscpu.txt"
$bench anytime --size 1280x720 --figure docs/anytime_profile.png --json "$out/anytime_1280x720.json" \
    | tee "$out/anytime_1280x720.md"
