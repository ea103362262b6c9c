#!/usr/bin/env bash
# Step 2: train PocketDP3 with the stock lerobot-train, evaluating on the point-cloud env every EVAL_FREQ steps.
# Usage: TASK=assembly-v3 DATA=outputs/data/assembly-v3 RUN=outputs/runs/assembly STEPS=1500 [RECIPE=cpu] examples/train.sh
# The log (needed by lerobot-pocketdp3-report for SR5 and the curve) goes to $RUN.log.
set -euo pipefail
export MUJOCO_GL="${MUJOCO_GL:-egl}"  # headless MuJoCo rendering (EGL; Mesa's llvmpipe without a GPU)
TASK="${TASK:-button-press-topdown-v3}"
DATA="${DATA:-outputs/data/$TASK}"
REPO_ID="${REPO_ID:-local/mw-$TASK}"
# adroit-* tasks (adroit-door, adroit-hammer, adroit-pen) run on adroit_pointcloud, the rest on MetaWorld.
case "$TASK" in adroit-*) ENV_TYPE="${ENV_TYPE:-adroit_pointcloud}" ;; *) ENV_TYPE="${ENV_TYPE:-metaworld_pointcloud}" ;; esac
RUN="${RUN:-outputs/runs/$TASK}"
VARIANT="${VARIANT:-tiny}"
STEPS="${STEPS:-1000}"
EVAL_FREQ="${EVAL_FREQ:-250}"
EVAL_EPISODES="${EVAL_EPISODES:-20}"
WORKERS="${WORKERS:-1}"
AMP="${AMP:-auto}"  # auto: bf16 autocast where the hardware runs bf16 natively, else fp32; true / false override
SEED="${SEED:-0}"
# The tracker and precision flags of the installed LeRobot (they differ between releases), from the Python
# beside lerobot-train.
PYTHON="${PYTHON:-$(dirname "$(command -v lerobot-train)")/python}"
RELEASE_FLAGS="$("$PYTHON" -m lerobot_pocketdp3.release_flags train-flags --amp "$AMP" --device cpu)"
# A named training recipe (python -m lerobot_pocketdp3.recipes list): "paper" (default) is the config's defaults,
# "cpu" the settings that learn most at small budgets. It gives the batch size unless BATCH is set.
RECIPE="${RECIPE:-paper}"
read -r recipe_batch RECIPE_FLAGS <<<"$("$PYTHON" -m lerobot_pocketdp3.recipes batch-and-flags "$RECIPE")"
[ -n "$recipe_batch" ] || exit 1  # the recipes module has said what was wrong
BATCH="${BATCH:-$recipe_batch}"

mkdir -p "$(dirname "$RUN")"
set -o pipefail
# shellcheck disable=SC2086  # RELEASE_FLAGS and RECIPE_FLAGS are lists of flags
lerobot-train \
  --policy.type=pocketdp3 --policy.variant="$VARIANT" --policy.device=cpu $RELEASE_FLAGS $RECIPE_FLAGS \
  --policy.push_to_hub=false \
  --dataset.repo_id="$REPO_ID" --dataset.root="$DATA" \
  --env.type="$ENV_TYPE" --env.task="$TASK" --env.use_pixels="${USE_PIXELS:-false}" --env.video_envs=4 \
  --env_eval_freq="$EVAL_FREQ" --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size="$EVAL_EPISODES" --eval.use_async_envs=false \
  --steps="$STEPS" --batch_size="$BATCH" --save_freq="$STEPS" --log_freq=50 \
  --num_workers="$WORKERS" --seed="$SEED" --output_dir="$RUN" ${TRAIN_ARGS:-} \
  2>&1 | tee "$RUN.log"
