#!/usr/bin/env bash
# The success side by side on the 2-core CPU (benchmarks/results/success_cpu_3tasks.md). The committed table has
# every cell of the first two calls; the third (DiffusionPolicy with its network defaults, about 18 CPU minutes
# a task) was run for the tasks the table shows, and the rest say "not run".
# One heavy job at a time; each call reuses the runs already in outputs/bench_success, so the calls can be made
# in any order, stopped and resumed. The last call only tables what is there.
#   bash benchmarks/success_cpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
S=(-m benchmarks.success --batch-size 64 --budget minutes:5 steps:400 --max-minutes 5 --episodes 20 --seeds 0)
TASKS=button-press-topdown-v3,assembly-v3,coffee-button-v3
"$PY" "${S[@]}" --tasks "$TASKS" --policies tiny,base --tag partial
"$PY" "${S[@]}" --tasks "$TASKS" --policies diffusion-small --tag partial
"$PY" "${S[@]}" --tasks "$TASKS" --policies diffusion --tag partial
"$PY" "${S[@]}" --tasks "$TASKS" --policies tiny,base,diffusion-small,diffusion --report-only --tag cpu_3tasks
