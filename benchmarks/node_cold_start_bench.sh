#!/usr/bin/env bash
# The deadline from start-up (docs/performance.md): a fresh hsm_node per run (defaults: no
# warmup_size, scale_policy auto), 30 synthetic frames per run counted from the first, three runs
# per row: 1 ms and 100 ms at 640x480, 300 ms at 1280x720.
# Writes benchmarks/results/node_cold_start_*.{json,md} and the machine's lscpu. About 5 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bench=${HSM_BENCH:-.venv/bin/hsm_bench}
out=benchmarks/results
mkdir -p "$out"
lscpu > "$out/node_cold_start_lscpu.txt"
uptime >> "$out/node_cold_start_lscpu.txt"  # the load the runs shared the machine with
$bench node --cold-starts 3 --frames 30 --size 640x480 --deadline-ms 1 100 \
    --json "$out/node_cold_start_640x480.json" | tee "$out/node_cold_start_640x480.md"
$bench node --cold-starts 3 --frames 30 --size 1280x720 --deadline-ms 300 \
    --json "$out/node_cold_start_1280x720.json" | tee "$out/node_cold_start_1280x720.md"
