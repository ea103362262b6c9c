#!/usr/bin/env bash
# The proof without hardware (README, "Real robot: depth camera to actions"), both pipelines at the same budget
# on button-press-topdown-v3: 10 expert demos (demo scenes 0-9), lerobot-train 1000 steps at batch 64 with bf16,
# lerobot-train's evaluation at step 1000 on 20 evaluation scenes (0-19). About 40 minutes on 2 CPU cores.
#   native: lerobot-pocketdp3-collect (points from the env's 128 x 128 render) -> lerobot-train on the points
#   depth:  480 x 640 depth recorded as lerobot-record does -> lerobot-pocketdp3-convert -> lerobot-train with the
#           depth step -> evaluation on the env's raw depth through the checkpoint's depth step
# Then the two ways to train from depth, timed (benchmarks/depth_training.py).
# Usage: OUT=outputs/depth_e2e bash benchmarks/depth_e2e.sh     (needs the sim extra; python/lerobot-* on PATH)
set -euo pipefail
OUT="${OUT:-outputs/depth_e2e}"
T=button-press-topdown-v3
BOX="-0.55 0.25 0.005 0.55 0.95 0.7"   # the task table's crop box (world frame)
KEY=observation.images.corner2_depth
mkdir -p "$OUT"

python -m lerobot_pocketdp3.collect --task $T --episodes 10 --root "$OUT/native_data" --repo-id local/mw-native \
  --no-image --no-progress --overwrite
TASK=$T DATA="$OUT/native_data" REPO_ID=local/mw-native RUN="$OUT/native_run" STEPS=1000 BATCH=64 EVAL_FREQ=1000 \
  WORKERS=1 SEED=0 bash examples/train.sh

python -m lerobot_pocketdp3.record_metaworld_depth --task $T --episodes 10 --root "$OUT/depth_data" \
  --repo-id local/mw-depth --check-frames 40 --no-progress --overwrite
python -m lerobot_pocketdp3.convert --root "$OUT/depth_data" --repo-id local/mw-depth --out "$OUT/depth_points" \
  --out-repo-id local/mw-depth-points --depth-key $KEY --box $BOX --no-progress --overwrite
TASK=$T DATA="$OUT/depth_points" REPO_ID=local/mw-depth-points RUN="$OUT/depth_run" STEPS=1000 BATCH=64 \
  EVAL_FREQ=1000 WORKERS=1 SEED=0 TRAIN_ARGS="--policy.depth_key=$KEY --env.use_depth=true" bash examples/train.sh

python -m benchmarks.depth_training --depth-root "$OUT/depth_data" --depth-repo-id local/mw-depth \
  --points-root "$OUT/depth_points" --points-repo-id local/mw-depth-points --box $BOX --steps 12 --log-freq 4 \
  --batch-size 64 --workers 1
