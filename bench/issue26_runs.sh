#!/usr/bin/env bash
# Issue 26's runs on argoverse1-3k, one thread each: the three score-gradient arms of one seed back to
# back (chain A: seeds 0 then 2; chain B: seed 1, then the 30-epoch learning curve). Resumable: rerun
# the same command after a stop. Usage: bash bench/issue26_runs.sh A|B
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
arms=(none=conf/experiments/detach_scores_none.yaml offsets=conf/experiments/detach_scores_offsets.yaml
      all=conf/experiments/detach_scores_all.yaml)
seeds() { for s in "$@"; do python bench/table.py --rows "${arms[@]}" --av1-3k --with bench/schedule_8ep.yaml \
          --seeds "$s" --out bench/results/issue26-3k --reference offsets; done; }
case "${1:?A or B}" in
  A) seeds 0 2 ;;
  B) seeds 1
     python bench/table.py --rows curve=conf/ablation/full.yaml --av1-3k --with bench/schedule_30ep.yaml \
         --seeds 0 --out bench/results/issue26-3k-curve ;;
esac
