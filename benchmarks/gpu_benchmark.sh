#!/bin/bash
# The GPU latency tables of docs/performance.md, for a lent CUDA machine (one command, ~5 min):
# 6 MP full resolution (F), half (H) and quarter (Q), per stage, fp32 and fp16, peak memory.
# Usage: benchmarks/gpu_benchmark.sh OUT_DIR   (after `pip install -e .` with a CUDA build of torch)
set -euo pipefail
out=${1:?usage: benchmarks/gpu_benchmark.sh OUT_DIR}
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.csv"
run() {  # name size max_disparity
    hsm_bench model --device cuda --sizes "$2" --max-disparity "$3" --baseline --backend eager fast \
        --precision fp32 fp16 --repeats 10 --warmup 3 --json "$out/model_$1.json" | tee "$out/model_$1.md"
}
run F 3072x2048 256
run H 1536x1024 128
run Q 768x512 128
