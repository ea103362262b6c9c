#!/usr/bin/env bash
# The paper's three Adroit/MetaWorld tables as run on the 2-core CPU (README "The paper's tables, side by side"):
#   main table   PocketDP3-base on the ten tasks, tiny on the three Adroit ones: 1000 steps at batch 64, bf16,
#                seed 0, 10 demos (demo scenes 0-9), evaluated by lerobot-train every 500 steps on 20 fresh
#                evaluation-stream scenes (seeds 0-19), SR5 over those evaluations, final success = the last one
#   ablation     the Vanilla-MLP and Vanilla-UNet denoisers (`--policy.denoiser=mlp|unet`) at the same budget on
#                door, hammer and pen
#   NFE          the main table's base checkpoints on door, hammer and pen at 1, 2, 5 and 10 DDIM steps, each on
#                the same 40 evaluation-stream scenes (seeds 100000..)
# plus `make demo TASK=adroit-door` (the main job on Adroit) and the Adroit cells of LeRobot's DiffusionPolicy (diffusion-small) for benchmarks/results/success_cpu_adroit.md
# (3 training minutes, as the rest of that table).
#
#   bash benchmarks/paper_tables_cpu.sh            # LANES=2 jobs side by side, one thread each
#   DEADLINE=06:40 bash benchmarks/paper_tables_cpu.sh   # start no job after DEADLINE - 8 min (UTC)
#   EXTRA_SEEDS="1 2" (default): the training seeds run after seed 0's tables, Adroit first
#
# Resumable: every run caches under outputs/bench_success (and outputs/nfe); a rerun trains only what is missing,
# then `python -m benchmarks.paper_tables` tables what is there.
set -uo pipefail
cd "$(dirname "$0")/.."
export PY=${PYTHON:-python} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MKL_NUM_THREADS=${MKL_NUM_THREADS:-1}
LANES=${LANES:-2}
LOGS=outputs/paper_tables_logs
mkdir -p "$LOGS"
MAIN="--batch-size 64 --budget steps:1000 --eval-freq 500 --success-from-training --episodes 20 --seeds 0"
ADROIT_DP="--batch-size 64 --budget minutes:3 --max-minutes 3 --episodes 20 --seeds 0"
RUNS=outputs/bench_success/runs
CKPT=steps1000_bs64_seed0_ev500x20_no_image/train/checkpoints/last/pretrained_model

jobs() {
  for t in adroit-door adroit-hammer adroit-pen; do echo "main_base_$t|$PY -m benchmarks.success $MAIN --tasks $t --policies base --tag partial_main_$t"; done
  for t in adroit-hammer adroit-pen; do echo "dp_$t|$PY -m benchmarks.success $ADROIT_DP --tasks $t --policies diffusion-small --tag partial_adroit_dp_$t"; done
  [ -f outputs/demo_adroit-door/summary.json ] || echo "demo_adroit-door|make demo TASK=adroit-door OUT=outputs/demo_adroit-door"
  for t in assembly-v3 disassemble-v3 hand-insert-v3 pick-place-wall-v3 push-v3 reach-wall-v3 stick-push-v3; do
    echo "main_base_$t|$PY -m benchmarks.success $MAIN --tasks $t --policies base --tag partial_main_$t"
  done
  for t in adroit-door adroit-hammer adroit-pen; do echo "main_tiny_$t|$PY -m benchmarks.success $MAIN --tasks $t --policies tiny --tag partial_main_tiny_$t"; done
  for t in door hammer pen; do
    [ -f "benchmarks/results/nfe_partial_cpu_$t.json" ] || echo "nfe_$t|$PY -m benchmarks.nfe --env-type adroit_pointcloud --run $t=$RUNS/adroit-$t/base/$CKPT --nfe 1,2,5,10 --episodes 40 --batch-size 40 --tag partial_cpu_$t"
  done
  for d in mlp unet; do
    for t in adroit-door adroit-hammer adroit-pen; do echo "ablation_${d}_$t|$PY -m benchmarks.success $MAIN --tasks $t --policies base-$d --tag partial_ablation_${d}_$t"; done
  done
  # more training seeds, as the CPU time allows: Adroit (base and tiny) first, then MetaWorld (base)
  for s in ${EXTRA_SEEDS:-1 2}; do
    for p in base tiny; do
      for t in adroit-door adroit-hammer adroit-pen; do echo "main_${p}_${t}_seed$s|$PY -m benchmarks.success ${MAIN/--seeds 0/--seeds $s} --tasks $t --policies $p --tag partial_main_${p}_${t}_seed$s"; done
    done
  done
  for s in ${EXTRA_SEEDS:-1 2}; do
    for t in assembly-v3 disassemble-v3 hand-insert-v3 pick-place-wall-v3 push-v3 reach-wall-v3 stick-push-v3; do
      echo "main_base_${t}_seed$s|$PY -m benchmarks.success ${MAIN/--seeds 0/--seeds $s} --tasks $t --policies base --tag partial_main_${t}_seed$s"
    done
  done
}

run_job() {  # "name|command": skipped when DEADLINE is near; its log in $LOGS/name.log
  local name=${1%%|*} args=${1#*|}
  if [ -n "${DEADLINE:-}" ] && [ $(( $(date -u -d "$DEADLINE" +%s) - $(date -u +%s) )) -lt 480 ]; then
    echo "skip $name (DEADLINE $DEADLINE)"; return 0
  fi
  local t0; t0=$(date +%s)
  if bash -c "$args" > "$LOGS/$name.log" 2>&1; then echo "done $name ($(( $(date +%s) - t0 )) s)"; else echo "FAILED $name: $LOGS/$name.log"; fi
}
export -f run_job
export LOGS DEADLINE

jobs | xargs -d '\n' -P "$LANES" -I{} bash -c 'run_job "$1"' _ {}
$PY -m benchmarks.paper_tables --seeds "0,$(echo ${EXTRA_SEEDS:-1 2} | tr ' ' ',')"
