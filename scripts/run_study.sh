#!/usr/bin/env bash
# The ten-task study of docs/study-plan.md, from the trained checkpoint to docs/results/, stage by
# stage, in the plan's order: everything that chooses (temperatures, selector, task screen, help
# threshold) reads calib-split data or greedy alone, and is on disk before the first ua episode
# of the test split runs. Every stage resumes: the recipes skip the episodes already in their
# out folder, and a stage whose output exists is skipped. Commit after each stage.
#
# Usage: bash scripts/run_study.sh [stage ...]      (default: every stage, in this order)
#   policy          copy the finished run's policy and snapshots to checkpoints/ten_task/
#   calib_demos     the 25 calib demos per task (from the reference manifest's seeds)
#   calibrate       shared and per-head temperatures of the final policy
#   sweep           the offline grid (5-fold CV on the calib demos) -> selector.json
#   online          the best 4 candidates and greedy on calib seeds 1,000,500+ -> the winner
#   screen          greedy on the first 30 test seeds: tasks at 0/30 are dropped (the plan's rule)
#   calib_rollouts  the winner on 50 calib seeds per task (1,001,000+): the success predictor's data
#   failure_calib   success model and certified help threshold from calib rollouts only
#   study           greedy, ua-uncalibrated, ua-calibrated(+abstain) on 150 (or 200) test seeds
#   released        the authors' released setting on the first 100 test seeds
#   quality         the 25 % and 50 % snapshots, greedy and ua-calibrated, 30 test seeds
#   report          docs/results/study.json (secondary comparisons on the first 100 seeds per
#                   task, as registered), quality.json and their figures
#   test_demos      25 expert demos per task of the test split (held out: conformal coverage only)
#   failure         failure prediction on the study's test rollouts, conformal voxel sets
# Environment: CKPT, CAL, OUT (below), NICE (default 0), WORKERS (collector workers, default 2).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
U="$BIN/uatorchrl"
RUN=runs/ten_task
CKPT=${CKPT:-checkpoints/ten_task/policy.pt}
CAL=${CAL:-checkpoints/ten_task/calibration}
OUT=${OUT:-outputs/ten_task}
NICE=${NICE:-0}
WORKERS=${WORKERS:-2}
MANIFEST=checkpoints/ten_task/demos_manifest.json
STEPS=6000
SNAPSHOTS=(1500 3000)
POOL=(collector.branching=true "collector.workers=$WORKERS" progress=false)

run() {
  echo "+ $*" >&2
  nice -n "$NICE" "$@"
}

py() { "$BIN/python" -c "$@"; }

# The online winner's temperatures (shared or per-head, as it was chosen with).
winner_temperatures() {
  py "import json,sys; c=json.load(open(sys.argv[1]))['chosen']
print(sys.argv[3] if c.get('temperature_mode') == 'per_head' else sys.argv[2])" \
    "$CAL/selector.json" "$CAL/temperatures.json" "$CAL/per_head/temperatures.json"
}

# The plan's sample-size rule: 200 seeds per task if the winner's discordance with greedy on the
# online check's calib seeds exceeds 0.25, else 150.
study_episodes() {
  py "import json,sys; o=json.load(open(sys.argv[1]))['online']
print(200 if o['candidates'][o['winner']]['discordance_with_greedy'] > 0.25 else 150)" \
    "$CAL/selector.json"
}

# The tasks that keep their place: greedy succeeded on at least one of the first 30 test seeds.
kept_tasks() {
  py "import json,sys; r=json.load(open(sys.argv[1]))['per_task']
short=[t for t, s in r.items() if s['greedy']['episodes'] < 30]
assert not short, f'the screen is unfinished for {short}: run the screen stage'
kept=[t for t, s in r.items() if s['greedy']['success'] > 0]
assert kept, 'greedy failed every screened seed of every task'
print('[' + ','.join(kept) + ']')" "$OUT/screen/results.json"
}

stage_policy() {
  py "import sys, torch
step = torch.load(sys.argv[1], map_location='cpu', weights_only=False)['step']
sys.exit(f'{sys.argv[1]} is at step {step} of {sys.argv[2]}: finish training first '
         '(scripts/resume_ten_task.sh)' if step < int(sys.argv[2]) else 0)" \
    "$RUN/checkpoint.pt" "$STEPS"
  cp "$RUN/policy.pt" "$CKPT"
  for s in "${SNAPSHOTS[@]}"; do cp "$RUN/policy_step$s.pt" "$(dirname "$CKPT")/"; done
}

stage_calib_demos() {
  run "$U" demos "tasks=[all]" split=calib episodes=25 reference_manifest="$MANIFEST" progress=false
}

stage_calibrate() {
  [ -f "$CAL/temperatures.json" ] || run "$U" calibrate checkpoint="$CKPT" out="$CAL"
  [ -f "$CAL/per_head/temperatures.json" ] ||
    run "$U" calibrate checkpoint="$CKPT" per_head=true out="$CAL/per_head"
}

stage_sweep() {
  [ -f "$CAL/selector.json" ] || run "$U" sweep checkpoint="$CKPT" "taus=[1.5,2,3,5]" \
    "search_sizes=[10,20]" "betas=[0.3,0.5]" "region_thresholds=[0.05]" released=true \
    "temperature_modes=[shared,per_head]" out="$CAL/selector.json"
}

stage_online() {
  run "$U" online-check checkpoint="$CKPT" selector_file="$CAL/selector.json" \
    temperatures="$CAL/temperatures.json" per_head_temperatures="$CAL/per_head/temperatures.json" \
    workers="$WORKERS" out="$OUT/online_check"
}

stage_screen() {
  run "$U" evaluate checkpoint="$CKPT" selector_file=null temperatures="$(winner_temperatures)" \
    "strategies=[greedy]" episodes=30 "${POOL[@]}" out="$OUT/screen"
}

stage_calib_rollouts() {
  run "$U" evaluate checkpoint="$CKPT" selector_file="$CAL/selector.json" \
    temperatures="$(winner_temperatures)" "tasks=$(kept_tasks)" split=calib seed_offset=1000 \
    episodes=50 "strategies=[ua-calibrated]" "${POOL[@]}" out="$OUT/calib"
}

stage_failure_calib() {
  [ -f "$OUT/failure_calib/uncertainty.json" ] || run "$U" failure calib="$OUT/calib" test=null \
    out="$OUT/failure_calib" selective_risk=max
}

stage_study() {
  run "$U" evaluate checkpoint="$CKPT" selector_file="$CAL/selector.json" \
    temperatures="$(winner_temperatures)" "tasks=$(kept_tasks)" episodes="$(study_episodes)" \
    "strategies=[greedy,ua-uncalibrated,ua-calibrated,ua-calibrated+abstain]" \
    abstain.report="$OUT/failure_calib/uncertainty.json" abstain.epsilon=0.2 \
    "${POOL[@]}" out="$OUT/study"
}

stage_released() {
  # the authors' released setting (uatorchrl/calibration/sweep.py RELEASED) on shared T
  local args
  mapfile -t args < <(py "from uatorchrl.calibration.sweep import RELEASED
for k, v in RELEASED.items(): print(f'selector.{k}={v}')")
  run "$U" evaluate checkpoint="$CKPT" selector_file=null temperatures="$CAL/temperatures.json" \
    "tasks=$(kept_tasks)" episodes=100 "strategies=[ua-calibrated]" "${args[@]}" \
    "${POOL[@]}" out="$OUT/released"
}

stage_quality() {
  local per_head="" ckpt temps
  if [ "$(winner_temperatures)" = "$CAL/per_head/temperatures.json" ]; then per_head=true; fi
  for s in "${SNAPSHOTS[@]}"; do
    ckpt="$(dirname "$CKPT")/policy_step$s.pt"
    temps="$CAL/step$s/temperatures.json"
    [ -f "$temps" ] || run "$U" calibrate checkpoint="$ckpt" out="$CAL/step$s"
    if [ -n "$per_head" ]; then
      temps="$CAL/step$s/per_head/temperatures.json"
      [ -f "$temps" ] || run "$U" calibrate checkpoint="$ckpt" per_head=true out="$CAL/step$s/per_head"
    fi
    run "$U" evaluate checkpoint="$ckpt" selector_file="$CAL/selector.json" temperatures="$temps" \
      "tasks=$(kept_tasks)" episodes=30 "strategies=[greedy,ua-calibrated]" "${POOL[@]}" \
      out="$OUT/quality_step$s"
  done
}

stage_report() {
  local quality=""
  for s in "${SNAPSHOTS[@]}"; do quality+="step$s@$s=$OUT/quality_step$s,"; done
  run "$U" study \
    "arms=[greedy=$OUT/study,ua-calibrated=$OUT/study,ua-uncalibrated=$OUT/study,released=$OUT/released:ua-calibrated]" \
    "secondary=[ua-uncalibrated vs greedy,released vs greedy,ua-calibrated vs ua-uncalibrated]" \
    secondary_seeds=100 \
    temperatures="$(winner_temperatures)" "quality=[${quality}final@$STEPS=$OUT/study]" \
    out=docs/results/study.json quality_out=docs/results/quality.json
}

stage_test_demos() {
  run "$U" demos "tasks=[all]" split=test episodes=25 progress=false
}

stage_failure() {
  run "$U" failure calib="$OUT/calib" test="$OUT/study" out="$OUT/failure" selective_risk=max \
    conformal.checkpoint="$CKPT" conformal.temperatures="$(winner_temperatures)"
  cp "$OUT/failure/uncertainty.json" docs/results/uncertainty.json
}

ALL=(policy calib_demos calibrate sweep online screen calib_rollouts failure_calib study released
  quality report test_demos failure)
stages=("$@")
[ ${#stages[@]} -gt 0 ] || stages=("${ALL[@]}")
for s in "${stages[@]}"; do
  if ! declare -F "stage_$s" >/dev/null; then
    echo "unknown stage '$s'; stages: ${ALL[*]}" >&2
    exit 2
  fi
done
for s in "${stages[@]}"; do
  echo "== $s ($(date -u +%H:%M:%S))" >&2
  "stage_$s"
done
