#!/usr/bin/env bash
# The real-image fine-tuning recipe: from the shipped weights (or the committed state named by
# INIT), on a rendered pool whose scenes span largest disparities of 8-384 px, with the camera
# model and log-uniform range fill, validated on real pairs at the default 256 px range.
#
#   bash scripts/train_real.sh [RUN_DIR] [ITERATIONS]
#
# RUN_DIR (default out/train_real) holds the pool and the run; running the script again resumes
# the run from RUN_DIR/run/last.pt (a finished run asked for more steps needs a larger ITERATIONS).
# LEARNING_RATE (default 1e-5; 1e-4 cost more real-image accuracy, see docs/training.md) is
# Adam's rate. REAL (default ../shared/real) is the folder with the real validation pairs (middlebury/, eth3d/);
# validation only, never training data. Export the best snapshot afterwards with
#   hsm_train --out RUN_DIR/run --export-weights FILE --snapshot STEP
# (the run's best_snapshot in its metadata, picked on the real pairs).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN_DIR=${1:-out/train_real}
ITERATIONS=${2:-2000}
REAL=${REAL:-../shared/real}
INIT=${INIT:-hsm_ros/weights/hsm_ros_default.pt}
LEARNING_RATE=${LEARNING_RATE:-1e-5}
PYTHON=${PYTHON:-.venv/bin/python}
validation=(--validation-dataset skimage:motorcycle)
for folder in middlebury eth3d; do
  if [ -d "$REAL/$folder" ]; then validation+=(--validation-dataset "$REAL/$folder"); fi
done
exec "$PYTHON" -m hsm_ros.cli.train --out "$RUN_DIR/run" --pool "$RUN_DIR/pool" \
  --render 160 --render-size 768x512 --render-max-disparity 384 \
  --init-weights "$INIT" --iterations "$ITERATIONS" --batch-size 4 --crop 512x256 384x384 \
  --search-ranges 128 192 256 384 --validation-ranges 256 --learning-rate "$LEARNING_RATE" \
  --validate-every 100 --checkpoint-every 300 "${validation[@]}"
