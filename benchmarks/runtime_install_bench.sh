#!/usr/bin/env bash
# The installations without torch (docs/export.md): fresh virtual environments of the runtime
# extra (pip install '.[runtime,ros]') and of the openvino extra beside one of the full install
# (pip install torch==2.13.0 '.[torch,ros]'), all non-editable from this checkout. For each: its
# size on disk and distributions, then from a cold process on a 1280x720 pair (motorcycle
# resized), the wall time of hsm_disparity to stage 3 (median of 3 runs) and of hsm_node from its
# start to its "ready" line (weights or stages loaded, warm-up done: the exported backends warm up
# at the export's camera size at every scale the policy may choose, the torch one on a 128x128
# pair). The stages are the shipped weights exported for 1280x720 with hsm_export's defaults.
# Writes benchmarks/results/runtime_install.md and the machine's lscpu. About 10 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_DISABLE_PIP_VERSION_CHECK=1
bin=${HSM_BIN:-.venv/bin}  # a development install: writes the pair and the export
out=benchmarks/results
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$out"
lscpu > "$out/runtime_install_lscpu.txt"

"$bin/python" - "$work" <<'PY'
import sys, cv2
from hsm_ros.bench.accuracy import motorcycle
pair = motorcycle()
for side, image in (("left", pair.left), ("right", pair.right)):
    cv2.imwrite(f"{sys.argv[1]}/{side}.png", cv2.resize(image, (1280, 720), interpolation=cv2.INTER_CUBIC)[:, :, ::-1])
PY
"$bin/hsm_export" --size 1280x720 --out "$work/stages" > /dev/null

python3 -m venv "$work/torch" && "$work/torch/bin/pip" install -q torch==2.13.0 '.[torch,ros]'
python3 -m venv "$work/runtime" && "$work/runtime/bin/pip" install -q '.[runtime,ros]'
python3 -m venv "$work/openvino" && "$work/openvino/bin/pip" install -q '.[openvino,ros]'
for venv in runtime openvino; do
    "$work/$venv/bin/python" -c 'import importlib.util, sys; sys.exit(importlib.util.find_spec("torch") is not None)' \
        || { echo "torch was installed into the $venv environment"; exit 1; }
done

median_disparity_s() {  # venv, backend arguments...: median wall seconds of 3 cold runs to stage 3
    local venv=$1; shift
    for run in 1 2 3; do
        local started=$(date +%s.%N)
        "$work/$venv/bin/hsm_disparity" "$work/left.png" "$work/right.png" --out "$work/pair_$venv" "$@" > /dev/null
        python3 -c "print(f'{$(date +%s.%N) - $started:.1f}')"
    done | sort -n | sed -n 2p
}

ready_s() {  # venv, ROS arguments...: seconds from hsm_node's start to its "ready" line
    local venv=$1; shift
    local log=$work/node.log started=$(date +%s.%N)
    ROS_DOMAIN_ID=77 "$work/$venv/bin/hsm_node" --ros-args "$@" > "$log" 2>&1 &
    local node=$!
    until grep -q "ready" "$log"; do
        kill -0 "$node" 2> /dev/null || { cat "$log"; exit 1; }
        sleep 0.05
    done
    python3 -c "print(f'{$(date +%s.%N) - $started:.1f}')"
    kill -INT "$node" && wait "$node" || true
}

size_mb() { du -sm "$work/$1/lib" | cut -f1; }
packages() { "$work/$1/bin/pip" list --format freeze 2> /dev/null | wc -l; }

exported=(--backend onnxruntime --exported "$work/stages")
{
    echo "| install | backend | site-packages MB | distributions | hsm_disparity to stage 3 s | hsm_node start to ready s |"
    echo "|---|---|---|---|---|---|"
    echo "| torch==2.13.0 '.[torch,ros]' | fast (the default) | $(size_mb torch) | $(packages torch) |" \
         "$(median_disparity_s torch) | $(ready_s torch) |"
    echo "| the same + onnxruntime, onnx | onnxruntime | | |" \
         "$("$work/torch/bin/pip" install -q onnxruntime onnx && median_disparity_s torch "${exported[@]}") |" \
         "$(ready_s torch -p backend:=onnxruntime -p exported:="$work/stages") |"
    echo "| '.[runtime,ros]' (no torch) | onnxruntime | $(size_mb runtime) | $(packages runtime) |" \
         "$(median_disparity_s runtime "${exported[@]}") |" \
         "$(ready_s runtime -p backend:=onnxruntime -p exported:="$work/stages") |"
    echo "| '.[openvino,ros]' (no torch) | auto (openvino) | $(size_mb openvino) | $(packages openvino) |" \
         "$(median_disparity_s openvino --backend auto --exported "$work/stages") |" \
         "$(ready_s openvino -p backend:=auto -p exported:="$work/stages") |"
} 2> /dev/null | tee "$out/runtime_install.md"
