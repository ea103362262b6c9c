#!/usr/bin/env bash
# Adroit success side by side on the 2-core CPU (benchmarks/results/success_cpu_adroit.md): door, hammer and pen,
# PocketDP3-tiny and -base, 3 training minutes each at batch 64, 20 evaluation-stream episodes (seeds 1000-1019);
# LeRobot's DiffusionPolicy (diffusion-small) on door, the cell the CPU budget allowed. Resumable: each call reuses
# the runs already in outputs/bench_success; the last call only tables what is there.
#   bash benchmarks/success_adroit_cpu.sh
# The cells it leaves out (DiffusionPolicy on hammer and pen) come from benchmarks/paper_tables_cpu.sh (its dp_* jobs,
# one torch thread each beside another job), i.e.
#   python -m benchmarks.success --batch-size 64 --budget minutes:3 --max-minutes 3 --episodes 20 --seeds 0 \
#     --tasks adroit-hammer --policies diffusion-small --tag partial_adroit_dp_adroit-hammer    (and adroit-pen)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
S=(-m benchmarks.success --batch-size 64 --budget minutes:3 --max-minutes 3 --episodes 20 --seeds 0)
TASKS=adroit-door,adroit-hammer,adroit-pen
# DEADLINE=HH:MM (UTC) stops the training calls in time for the table (finished runs are kept and tabled).
left() { if [ -n "${DEADLINE:-}" ]; then echo $(( $(date -u -d "$DEADLINE" +%s) - $(date -u +%s) )); else echo 86400; fi; }
[ "$(left)" -gt 300 ] && timeout "$(left)" "$PY" "${S[@]}" --tasks "$TASKS" --policies tiny,base --tag partial_adroit || true
[ "$(left)" -gt 480 ] && timeout "$(left)" "$PY" "${S[@]}" --tasks adroit-door --policies diffusion-small --tag partial_adroit || true
"$PY" "${S[@]}" --tasks "$TASKS" --policies tiny,base,diffusion-small --report-only --tag cpu_adroit
