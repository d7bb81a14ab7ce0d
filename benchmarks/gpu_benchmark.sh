#!/bin/bash
# The GPU latency tables of docs/performance.md, for a lent CUDA machine (one command, ~5 min):
# 6 MP full resolution (F), half (H) and quarter (Q), per stage, fp32 and fp16, peak memory; and,
# where ONNX Runtime has its TensorRT provider (onnxruntime-gpu), backend tensorrt beside fast.
# Usage: benchmarks/gpu_benchmark.sh OUT_DIR   (after `pip install -e '.[export]'` with a CUDA build of torch)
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
# backend tensorrt: hsm_bench exports the stages for each size, then times the TensorRT engines
# (fp16 and fp32) that ONNX Runtime builds of them beside the fast torch backend.
if python -c "import onnxruntime, sys; sys.exit('TensorrtExecutionProvider' not in onnxruntime.get_available_providers())"; then
    tensorrt() {  # name size max_disparity
        hsm_bench model --device cuda --sizes "$2" --max-disparity "$3" --backend fast tensorrt \
            --precision fp16 fp32 --repeats 10 --warmup 3 --json "$out/tensorrt_$1.json" | tee "$out/tensorrt_$1.md"
    }
    tensorrt F 3072x2048 256
    tensorrt H 1536x1024 128
else
    echo "backend tensorrt not timed: this ONNX Runtime has no TensorrtExecutionProvider (pip install onnxruntime-gpu" \
         "with TensorRT's libraries)" | tee "$out/tensorrt.txt"
fi
