#!/usr/bin/env bash
# The anytime contract at the subscriber (docs/performance.md): hsm_node in its own process, 200
# frames per run at 640x480 and 1280x720 with the node's defaults (search range, scale_policy
# auto), with and without a competing busy process; then the node's overhead against the matcher
# alone at 640x480, D=128, at input scale 1 (scale_policy fixed, so that both run the same work),
# with the subscriber taking every stage topic, then only disparity, then with the stage topics
# switched off in the node.
# Writes benchmarks/results/node_deadline_*.{json,md}. About 20 minutes on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bench=${HSM_BENCH:-.venv/bin/hsm_bench}
out=benchmarks/results
mkdir -p "$out"
lscpu > "$out/node_deadline_lscpu.txt"
$bench node --frames 200 --size 640x480 --deadline-ms 250 --load 0 1 --json "$out/node_deadline_640x480.json" \
    | tee "$out/node_deadline_640x480.md"
$bench node --frames 200 --size 1280x720 --deadline-ms 700 --load 0 1 --json "$out/node_deadline_1280x720.json" \
    | tee "$out/node_deadline_1280x720.md"
$bench node --frames 100 --size 640x480 --max-disparity 128 --deadline-ms 0 200 350 --param scale_policy:=fixed \
    --json "$out/node_overhead_640x480_d128.json" | tee "$out/node_overhead_640x480_d128.md"
$bench node --frames 100 --size 640x480 --max-disparity 128 --param scale_policy:=fixed --final-only \
    --json "$out/node_overhead_640x480_d128_final_only.json" | tee "$out/node_overhead_640x480_d128_final_only.md"
$bench node --frames 100 --size 640x480 --max-disparity 128 --param scale_policy:=fixed --param publish_stages:=false \
    --final-only --json "$out/node_overhead_640x480_d128_no_stages.json" | tee "$out/node_overhead_640x480_d128_no_stages.md"
