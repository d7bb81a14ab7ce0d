#!/usr/bin/env bash
# hsm_node from a cold start on each CPU backend (docs/export.md): the shipped weights exported
# for 1280x720 with hsm_export's defaults, then a fresh node per run (scale_policy auto, no
# warmup_size: the exported backends warm up at the export's camera size), 30 synthetic frames
# per run counted from the first, three runs per backend, 300 ms deadline: fast (torch, the
# default), openvino, onnxruntime and auto.
# Writes benchmarks/results/node_backends_1280x720_*.{json,md} and the machine's lscpu. About 10 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${HSM_BIN:-.venv/bin}
out=benchmarks/results
stages=out/node_backends_stages  # relative: the reports name it as it is here
rm -rf "$stages"
mkdir -p "$out"
lscpu > "$out/node_backends_lscpu.txt"
uptime >> "$out/node_backends_lscpu.txt"  # the load the runs shared the machine with
"$bin/hsm_export" --size 1280x720 --out "$stages" | tee "$out/node_backends_export.txt"
for backend in fast openvino onnxruntime auto; do
    params=(--backend "$backend")
    [ "$backend" = fast ] || params+=(--exported "$stages")
    "$bin/hsm_bench" node --cold-starts 3 --frames 30 --size 1280x720 --deadline-ms 300 "${params[@]}" \
        --json "$out/node_backends_1280x720_$backend.json" | tee "$out/node_backends_1280x720_$backend.md"
done
