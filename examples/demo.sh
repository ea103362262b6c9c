#!/usr/bin/env bash
# The main job: 10 expert demos -> PocketDP3-tiny with lerobot-train -> lerobot-eval over 20 seeded episodes,
# on the CPU, with local data only. Run through `make demo` (which creates the environment first).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled PYTHONWARNINGS="${PYTHONWARNINGS:-ignore}"
export TASK="${TASK:-button-press-topdown-v3}"
OUT="${OUT:-outputs/demo}"
export DATA="$OUT/data/$TASK" RUN="$OUT/train" EVAL_OUT="$OUT/eval"
# Defaults per task, chosen for at most 10 minutes in all on a 2-core CPU of either class (AVX2 in fp32, AMX in
# bf16): PocketDP3-tiny, 1500 steps at batch 64, evaluated on 10 episodes at 750 and 1500 too (the final
# lerobot-eval takes 20); assembly-v3 (hard) trains PocketDP3-base, which learns it in fewer samples than tiny
# (README "The suites"). VARIANT, STEPS, BATCH, EVAL_FREQ and EVAL_EPISODES can each be set.
default_variant=tiny default_steps=1500 default_batch=64 default_eval_freq=750
case "$TASK" in
  assembly-v3) default_variant=base ;;
esac
export VARIANT="${VARIANT:-$default_variant}" STEPS="${STEPS:-$default_steps}" BATCH="${BATCH:-$default_batch}"
export EVAL_FREQ="${EVAL_FREQ:-$default_eval_freq}" EVAL_EPISODES="${EVAL_EPISODES:-10}"
# The training recipe (python -m lerobot_pocketdp3.recipes list): "paper" is the config's defaults.
export RECIPE="${RECIPE:-paper}"
# bf16 autocast where this machine runs bf16 natively (AMX / AVX512-BF16 CPU, CUDA), else fp32; AMP=true|false overrides.
export AMP="${AMP:-auto}"
precision="$(python -m lerobot_pocketdp3.precision --request "$AMP" --describe)"
start=$(date +%s)

# LeRobot prints a long torchcodec/FFmpeg warning at import on machines without FFmpeg; it is harmless here
# (no videos are decoded), so the demo's console drops it. Full logs stay in $OUT/*.log.
quiet() { grep -v -E "torchcodec|libtorchcodec|FFmpeg|ffmpeg|libav|ctypes|_dlopen|load_library|OSError|^\s*\^+\s*$|^Traceback|^  File |^\s*$|direct cause|raise OSError|version [0-9]+:|full-shared|runtime dependency|compatibility|is not compatible|for each of those|Errors for versions|version is relevant|torch.ops.load|self._handle|Likely causes|\[start of|\[end of|The following exceptions|table:" || true; }

mkdir -p "$OUT"
echo "== 1/3 collect 10 expert demos of $TASK"
examples/collect.sh 2>&1 | tee "$OUT/collect.log" | quiet
t_collect=$(date +%s)
echo "== 2/3 train PocketDP3-$VARIANT for $STEPS steps (batch $BATCH, $precision, recipe $RECIPE)$([ "$EVAL_FREQ" -gt 0 ] && echo ", evaluating every $EVAL_FREQ steps on $EVAL_EPISODES episodes")"
rm -rf "$RUN"
examples/train.sh 2>&1 | tr '\r' '\n' | grep --line-buffered -E "ot_train.py.*(step:[0-9]+[0-9K]* |Eval policy|End of training)|Suite overall" \
  | sed -u -E "s/.*ot_train.py:[0-9]+ //; s/.*'pc_success': ([0-9]+)[0-9.]*, 'n_episodes': ([0-9]+).*/  success \1% of \2 episodes/" || true
[ -f "$RUN/checkpoints/last/pretrained_model/model.safetensors" ] || { tail -20 "$RUN.log"; echo "training failed: see $RUN.log" >&2; exit 1; }
t_train=$(date +%s)
echo "== 3/3 evaluate the final EMA weights with lerobot-eval (20 episodes, seeds 1000-1019)"
CKPT="$RUN/checkpoints/last/pretrained_model" examples/evaluate.sh > "$OUT/eval.log" 2>&1 || { tail -20 "$OUT/eval.log"; exit 1; }
t_eval=$(date +%s)

python examples/summary.py --out "$OUT" --task "$TASK" \
  --seconds "collect=$((t_collect - start)),train=$((t_train - t_collect)),eval=$((t_eval - t_train)),total=$((t_eval - start))" \
  2>&1 | quiet
