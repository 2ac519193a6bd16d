#!/usr/bin/env bash
# The installer study on one GPU, in one go (about 25 minutes on an H100):
#   1. the predicates judged by their consequences for the demonstrator, the perfect expert and
#      a noisy demonstrator (1,024 worlds, 600 steps), before and after recalibration, with the
#      takeover rate of each pilot as the policy under control sharing;
#   2. the full method (configs/qc_fql.yaml, state observations, 20 demonstrations) trained for
#      TRAIN_MIN minutes with the recalibrated installer, in parallel with step 1;
#   3. the predicates judged for the agent after behaviour cloning and after training as the
#      pilot, and its takeover rate;
#   4. the trained policy exported (PyTorch + the JAX policy directory), before step 3.
# Usage: bash experiments/installer_study.sh OUT_DIR [TRAIN_MIN] [extra --set overrides...]
# Environment: STUDY_PILOTS (step 1's pilots; empty skips step 1), STUDY_ALSO (configs trained
# beside step 2 with the same time limit and overrides, e.g. "hil_serl qc_fql_no_interv": their
# curves and final evaluations land in OUT_DIR/<config>/), STUDY_JUDGE (step 3's agents: both
# (after BC and final, the default), final, or none).
set -euo pipefail
out=${1:?usage: installer_study.sh OUT_DIR [TRAIN_MIN] [KEY=VALUE ...]}
train_min=${2:-12}
shift $(( $# > 1 ? 2 : 1 ))
mkdir -p "$out"
# whatever happens, one file to carry away: everything but the run directory's checkpoints
trap 'tar -czf "$out.tar.gz" --exclude=runs -C "$(dirname "$out")" "$(basename "$out")"' EXIT
export PYTHONUNBUFFERED=1
# run from the checkout's root: the experiments import iil_jax from it when it is not installed
export PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}$(pwd)"
# two JAX processes share the GPU: neither may take 75% of its memory up front
export XLA_PYTHON_CLIENT_PREALLOCATE=false

train() {  # CONFIG RUN_ROOT LOG
  python -m iil_jax.train --config "configs/$1.yaml" \
    --set env.impl=warp train.time_limit_min="$train_min" train.run_dir="$2" \
          train.checkpoint_buffer=false train.checkpoint_every=0 "${overrides[@]}" > "$3" 2>&1
}
collect() {  # RUN_ROOT DEST: the run's curves and final evaluation
  local run
  run=$(ls -d "$1"/*/ | head -n 1)
  cp "$run/metrics.jsonl" "$run/curves.png" "$run/final_eval.json" "$run/config.yaml" "$2/"
}
overrides=("$@")
train qc_fql "$out/runs" "$out/train.log" &
pids=($!)
for other in ${STUDY_ALSO:-}; do
  mkdir -p "$out/$other"
  train "$other" "$out/$other/runs" "$out/$other/train.log" &
  pids+=($!)
done

pilots=${STUDY_PILOTS-demonstrator,expert,noisy}
if [[ -n "$pilots" ]]; then
  python experiments/eval_predicates.py --impl warp --episodes 1024 --steps 600 \
    --pilots "$pilots" --settings before,default --sharing --sharing-steps 600 \
    --sharing-settings "${STUDY_SHARING_SETTINGS:-before,default}" \
    --out "$out/eval_predicates_pilots.json" > "$out/eval_predicates_pilots.log" 2>&1 || true
fi

for pid in "${pids[@]}"; do wait "$pid" || echo "a training run exited with $?" >> "$out/train.log"; done
run=$(ls -d "$out"/runs/*/ | head -n 1)
collect "$out/runs" "$out"
for other in ${STUDY_ALSO:-}; do collect "$out/$other/runs" "$out/$other" || true; done
python -m iil_jax.export "$run" --out "$out/policy" > "$out/export.log" 2>&1 || true
# the agent after behaviour cloning (checkpoint 0) and at the end of training as pilots
judge=${STUDY_JUDGE:-both}
judged="run:$run"
[[ "$judge" == both ]] && judged="run:${run}checkpoints/0,$judged"
[[ "$judge" == none ]] || python experiments/eval_predicates.py --impl warp --episodes 1024 --steps 600 \
  --pilots "$judged" --settings before,default --sharing \
  --sharing-steps 600 --sharing-settings default \
  --out "$out/eval_predicates_agent.json" > "$out/eval_predicates_agent.log" 2>&1 || true
echo "study done: $out.tar.gz"
