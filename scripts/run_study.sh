#!/usr/bin/env bash
# The ten-task study of docs/study-plan.md, from the trained checkpoint to docs/results/, stage by
# stage, in the plan's order: everything that chooses (temperatures, selector, task screen, help
# threshold) reads calib-split data or greedy alone, and is on disk before the first ua episode
# of the test split runs. Every stage resumes: the recipes skip the episodes already in their
# out folder, and a stage whose output exists is skipped. Commit after each stage: OUT
# (outputs/ten_task) is tracked by git (.gitignore ignores the rest of outputs/), so a stage
# stopped in one checkout resumes from the committed episodes in another. The stages update the
# shipped calibrations and results on purpose, so their commands pass write_shipped=true.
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
#   test_demos      25 expert demos per kept task of the test split (held out: conformal coverage only)
#   failure         failure prediction on the study's test rollouts, conformal voxel sets
# The second study (docs/study-plan.md, "deployment under change"), after the first:
#   var_experts      the experts on 20 seeds of every task under each preset (the task rule)
#   var_degradation  greedy on the first 30 test seeds under each preset at m = 0.5, 1, 2
#   var_choose       the second variation: the preset (not distractors) that hurts greedy most
#   var_calib_demos, var_calibrate, var_sweep, var_online   choosing on the variation's calib data
#                    (the online check also runs the released setting: docs/study-plan.md "Changes")
#   var_study        greedy, ua-uncalibrated, ua-calibrated on 100 varied test seeds per task
#   var_report       the second study's analysis (docs/results/distractors/study.json, its
#                    gain_per_task.png and the second variation's), docs/results/variations.json,
#                    success_vs_magnitude.png
# The third study (docs/study-plan.md, "a selector tuned per task"), after the first:
#   tune             greedy and 7 candidate selectors on calib seeds 1,002,000-079, successive
#                    elimination and the guard -> TUNED/profile.json with the evidence
#   tune_freeze      the finished profile -> $CAL/profile.json (commit it before tuned_study)
#   tuned_study      greedy, tuned (ua-calibrated with the profile) and tuned-uncalibrated on test
#                    seeds 2,000,150+: all three on 100 per task, greedy and tuned on 200
#   tuned_global     the first study's selector on every task (its ua-calibrated), first 100
#   tuned_report     docs/results/tuned_study.json and its gain-per-task figure
#   failure_cv       the success predictor, settings by cross-validation on calib rollouts, its
#                    ECE on the global arm's test episodes -> docs/results/uncertainty_cv.json
# The fourth study (docs/study-plan.md, "calibration of an over-confident policy"):
#   oc_train         fine-tune the ten-task model on 10 train demos per task without augmentation
#                    (OC_RUN, default runs/overconfident; OC_STEPS, default 6000)
#   oc_calibrate     every snapshot's temperatures -> docs/results/regimes.json, the T figure
#   oc_choose        the first snapshot with T > 1.5 on 4 of 8 study tasks -> OC/policy.pt and
#                    its calibration (OC, default checkpoints/overconfident); then oc_calibrate
#                    again adds its per-head temperatures to the table
#   oc_select        the selector: offline sweep, online check on calib seeds 1,000,600-619
#   oc_study         greedy, ua-uncalibrated, ua-calibrated on test seeds 2,000,400-499
#   oc_report        docs/results/overconfident_study.json
# The fifth study (docs/study-plan.md, "a longer-trained model"):
#   long_demos       the ten-task run's 80 train demos per task again, from its demo manifest
#   long_train       the ten-task run extended from step 6,000 by a warm restart to LONG_STEPS
#                    (default 12000) in LONG_RUN (default runs/ten_task_long), a snapshot at 9,000
#   long_record      (run by long_train) which train demos this regeneration holds, against the
#                    reference manifest -> LONG_RUN/demo_regenerations.jsonl
#   long_keep        the run's state (checkpoint, logs, snapshots; once finished, its policy)
#                    -> LONG_KEEP (default checkpoints/ten_task_long/run_state), to commit:
#                    long_train resumes from it in a checkout without the run folder
#   long_choose      the finished run's policy and 9,000-step snapshot -> LONG (default
#                    checkpoints/ten_task_long), its calibration (shared, per head); from
#                    LONG_KEEP where the checkout has no run folder (no train demos needed)
#   long_select      the selector: offline sweep, online check on calib seeds 1,000,640-659
#   long_study       greedy, ua-uncalibrated, ua-calibrated on test seeds 2,000,400-499
#   long_base        the 6,000-step model's greedy on the same seeds
#   long_default     the longer model's greedy on the six-task model's six tasks and its seeds
#                    2,000,000-049, every task cut at 10 keyframes (the default-checkpoint rule)
#   long_default_base, long_default_shipped
#                    the same for the 6,000-step model and the six-task model, played here
#   long_report      docs/results/long_study.json (its policies compared across checkpoints) and
#                    docs/results/long_default.json (the three default-checkpoint runs, paired)
# The var_* stages from var_calib_demos on take VARIATION (default distractors); run them again
# with VARIATION=$(cat outputs/ten_task/variations/second_variation) if var_choose names one.
# Environment: CKPT, CAL, OUT, RESULTS (below), NICE (default 0), WORKERS (collector workers,
# default 2); RUN, STEPS and SNAPSHOTS (the training run, its final step and its snapshots' steps);
# DEMOS (the demo root long_train checks, default data/demos); BIN (the virtual environment's
# bin folder; tests/test_run_study.py points it at a stand-in).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
U="$BIN/uatorchrl"
RUN=${RUN:-runs/ten_task}
CKPT=${CKPT:-checkpoints/ten_task/policy.pt}
CAL=${CAL:-checkpoints/ten_task/calibration}
OUT=${OUT:-outputs/ten_task}
RESULTS=${RESULTS:-docs/results}
NICE=${NICE:-0}
WORKERS=${WORKERS:-2}
MANIFEST=checkpoints/ten_task/demos_manifest.json
STEPS=${STEPS:-6000}
read -r -a SNAPSHOTS <<<"${SNAPSHOTS:-1500 3000}"
# Each task's episodes end at success or at twice its longest expert demo (keyframes, from the
# reference manifest): the six-task study's rule (10 = 2 x 5 for every task), per task. The env's
# own budget (and the time feature the policy saw in training) stays 25.
CUTS=$("$BIN/python" -c "import json,sys
m=json.load(open(sys.argv[1]))['tasks']
print('{' + ', '.join(f'{t}: {2 * max(e[\"keyframes\"] for e in v[\"splits\"][\"train\"][\"kept\"].values())}'
                      for t, v in sorted(m.items())) + '}')" "$MANIFEST")
POOL=(collector.branching=true "collector.workers=$WORKERS" "collector.max_keyframes_per_task=$CUTS"
  progress=false)
VARIATION=${VARIATION:-distractors}
PRESETS=(distractors camera_shift stale_calibration depth_noise)
MAGNITUDES=(0.5 1 2)
VAR_OUT=$OUT/variations

run() {
  echo "+ $*" >&2
  nice -n "$NICE" "$@"
}

# A check that fails stops the whole script: most run inside "$(...)" as a command's argument,
# where set -e does not look (an empty tasks= would mean every task), so it signals the script.
py() {
  "$BIN/python" -c "$@" || {
    echo "run_study.sh: stopped, the check above failed" >&2
    kill -TERM $$
    exit 1
  }
}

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
  if [ ! -f "$RUN/checkpoint.pt" ]; then
    echo "$RUN/checkpoint.pt not found: resume the run first (scripts/resume_ten_task.sh)" >&2
    exit 1
  fi
  py "import sys, torch
step = torch.load(sys.argv[1], map_location='cpu', weights_only=False)['step']
sys.exit(f'{sys.argv[1]} is at step {step} of {sys.argv[2]}: finish training first '
         '(scripts/resume_ten_task.sh)' if step < int(sys.argv[2]) else 0)" \
    "$RUN/checkpoint.pt" "$STEPS"
  cp "$RUN/policy.pt" "$CKPT"
  local s dest
  for s in "${SNAPSHOTS[@]}"; do
    # a snapshot exported on another checkout is only in the committed folder
    dest="$(dirname "$CKPT")/policy_step$s.pt"
    if [ -f "$RUN/policy_step$s.pt" ]; then
      cp "$RUN/policy_step$s.pt" "$dest"
    elif [ ! -f "$dest" ]; then
      echo "policy_step$s.pt is in neither $RUN nor $(dirname "$CKPT")" >&2
      exit 1
    fi
  done
}

stage_calib_demos() {
  run "$U" demos "tasks=[all]" split=calib episodes=25 reference_manifest="$MANIFEST" progress=false
}

stage_calibrate() {
  [ -f "$CAL/temperatures.json" ] || run "$U" calibrate write_shipped=true checkpoint="$CKPT" out="$CAL"
  [ -f "$CAL/per_head/temperatures.json" ] ||
    run "$U" calibrate write_shipped=true checkpoint="$CKPT" per_head=true out="$CAL/per_head"
}

stage_sweep() {
  [ -f "$CAL/selector.json" ] || run "$U" sweep write_shipped=true checkpoint="$CKPT" "taus=[1.5,2,3,5]" \
    "search_sizes=[10,20]" "betas=[0.3,0.5]" "region_thresholds=[0.05]" released=true \
    "temperature_modes=[shared,per_head]" out="$CAL/selector.json"
}

stage_online() {
  run "$U" online-check write_shipped=true checkpoint="$CKPT" selector_file="$CAL/selector.json" \
    temperatures="$CAL/temperatures.json" per_head_temperatures="$CAL/per_head/temperatures.json" \
    workers="$WORKERS" max_keyframes_per_task="$CUTS" out="$OUT/online_check"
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
    [ -f "$temps" ] || run "$U" calibrate write_shipped=true checkpoint="$ckpt" out="$CAL/step$s"
    if [ -n "$per_head" ]; then
      temps="$CAL/step$s/per_head/temperatures.json"
      [ -f "$temps" ] || run "$U" calibrate write_shipped=true checkpoint="$ckpt" per_head=true out="$CAL/step$s/per_head"
    fi
    run "$U" evaluate checkpoint="$ckpt" selector_file="$CAL/selector.json" temperatures="$temps" \
      "tasks=$(kept_tasks)" episodes=30 "strategies=[greedy,ua-calibrated]" "${POOL[@]}" \
      out="$OUT/quality_step$s"
  done
}

stage_report() {
  local quality=""
  for s in "${SNAPSHOTS[@]}"; do quality+="step$s@$s=$OUT/quality_step$s,"; done
  run "$U" study write_shipped=true \
    "arms=[greedy=$OUT/study,ua-calibrated=$OUT/study,ua-uncalibrated=$OUT/study,released=$OUT/released:ua-calibrated]" \
    "secondary=[ua-uncalibrated vs greedy,released vs greedy,ua-calibrated vs ua-uncalibrated]" \
    secondary_seeds=100 \
    temperatures="$(winner_temperatures)" "quality=[${quality}final@$STEPS=$OUT/study]" \
    out="$RESULTS/study.json" quality_out="$RESULTS/quality.json"
}

stage_test_demos() {
  # the study's tasks (the two the screen dropped have no rollouts to pair the sets with)
  run "$U" demos "tasks=$(kept_tasks)" split=test episodes=25 progress=false
}

stage_failure() {
  # with the regenerated first keyframes (python scripts/first_keyframe.py) when they are there
  local fk=()
  [ -d "$OUT/first_keyframe/test" ] && fk=(first_keyframe="$OUT/first_keyframe")
  run "$U" failure calib="$OUT/calib" test="$OUT/study" out="$OUT/failure" selective_risk=max \
    conformal.checkpoint="$CKPT" conformal.temperatures="$(winner_temperatures)" \
    "conformal.tasks=$(kept_tasks)" "${fk[@]}"
  cp "$OUT/failure/uncertainty.json" "$RESULTS/uncertainty.json"
}

# The tasks of a variation: kept by the screen, and at least 10 of 20 varied expert episodes
# that succeed and replay (the plan's expert rule; experts.json's rows are '<preset>@1').
var_tasks() {
  py "import json,sys; kept=sys.argv[2].strip('[]').split(',')
rows=[r for r in json.load(open(sys.argv[1])) if r['variation'] == sys.argv[3] + '@1']
assert rows, f'no expert rows for {sys.argv[3]} at m = 1: run the var_experts stage'
ok={r['task'] for r in rows if r['replay_success'] >= 10}
print('[' + ','.join(t for t in kept if t in ok) + ']')" \
    "$VAR_OUT/experts.json" "$(kept_tasks)" "$1"
}

# A variation's winner temperatures (as winner_temperatures, in its own calibration folder).
var_temperatures() {
  CAL="$CAL/$VARIATION" winner_temperatures
}

stage_var_experts() {
  mkdir -p "$VAR_OUT"
  # resumes: the rows already in experts.json (same seeds) are kept, the rest run
  run "$BIN/python" scripts/variation_experts.py --tasks all --variations "${PRESETS[@]}" \
    --seeds 20 --workers "$WORKERS" --json "$VAR_OUT/experts.json"
}

stage_var_degradation() {
  local p m
  for p in "${PRESETS[@]}"; do
    for m in "${MAGNITUDES[@]}"; do
      run "$U" evaluate checkpoint="$CKPT" selector_file=null temperatures="$(winner_temperatures)" \
        "tasks=$(var_tasks "$p")" "strategies=[greedy]" episodes=30 variation.preset="$p" \
        variation.magnitude="$m" "${POOL[@]}" out="$VAR_OUT/degradation/$p@$m"
    done
  done
}

stage_var_choose() {
  # the largest drop of greedy's equal-weight mean success at m = 1 against the screen's
  # nominal greedy on the same 30 seeds (greedy's episodes alone: no ua episode is read)
  py "import json,sys
def mean(path, tasks=None):
    r = json.load(open(path))['per_task']
    tasks = tasks or list(r)
    return sum(r[t]['greedy']['success'] for t in tasks) / len(tasks), tasks
drops = {}
for p in sys.argv[3:]:
    varied, tasks = mean(f'{sys.argv[1]}/degradation/{p}@1/results.json')
    drops[p] = mean(sys.argv[2], tasks)[0] - varied
worst = max(drops, key=drops.get)
print(json.dumps(drops))
open(f'{sys.argv[1]}/second_variation', 'w').write('' if worst == 'distractors' else worst)
print('second variation:', 'none (distractors hurt most)' if worst == 'distractors' else worst)" \
    "$VAR_OUT" "$OUT/screen/results.json" "${PRESETS[@]}"
}

stage_var_calib_demos() {
  run "$U" demos "tasks=$(var_tasks "$VARIATION")" split=calib episodes=25 \
    variation.preset="$VARIATION" out="data/demos_$VARIATION" progress=false
}

stage_var_calibrate() {
  local c="$CAL/$VARIATION"
  [ -f "$c/temperatures.json" ] || run "$U" calibrate write_shipped=true checkpoint="$CKPT" demos="data/demos_$VARIATION" \
    "tasks=$(var_tasks "$VARIATION")" compare_temperatures="$CAL/temperatures.json" out="$c"
  [ -f "$c/per_head/temperatures.json" ] || run "$U" calibrate write_shipped=true checkpoint="$CKPT" per_head=true \
    demos="data/demos_$VARIATION" "tasks=$(var_tasks "$VARIATION")" out="$c/per_head"
}

stage_var_sweep() {
  local c="$CAL/$VARIATION"
  [ -f "$c/selector.json" ] || run "$U" sweep write_shipped=true checkpoint="$CKPT" demos="data/demos_$VARIATION" \
    "tasks=$(var_tasks "$VARIATION")" "taus=[1.5,2,3,5]" "search_sizes=[10,20]" "betas=[0.3,0.5]" \
    "region_thresholds=[0.05]" released=true "temperature_modes=[shared,per_head]" \
    out="$c/selector.json"
}

stage_var_online() {
  local c="$CAL/$VARIATION"
  run "$U" online-check write_shipped=true checkpoint="$CKPT" selector_file="$c/selector.json" \
    temperatures="$c/temperatures.json" per_head_temperatures="$c/per_head/temperatures.json" \
    "tasks=$(var_tasks "$VARIATION")" variation.preset="$VARIATION" workers="$WORKERS" \
    max_keyframes_per_task="$CUTS" include_released=true out="$VAR_OUT/$VARIATION/online_check"
}

stage_var_study() {
  run "$U" evaluate checkpoint="$CKPT" selector_file="$CAL/$VARIATION/selector.json" \
    temperatures="$(var_temperatures)" "tasks=$(var_tasks "$VARIATION")" episodes=100 \
    "strategies=[greedy,ua-uncalibrated,ua-calibrated]" variation.preset="$VARIATION" \
    "${POOL[@]}" out="$VAR_OUT/$VARIATION/study"
}

stage_var_report() {
  # The second study's registered analysis (docs/study-plan.md, "Second study"): under
  # distractors ua-calibrated - greedy (primary), ua-uncalibrated - greedy and ua-calibrated -
  # ua-uncalibrated (Holm), and the second variation's ua-calibrated - greedy if var_choose named
  # one (in the Holm family) -> $RESULTS/distractors/study.json and gain_per_task.png beside it.
  local d="$VAR_OUT/distractors/study" second="" p m
  local arms="greedy=$d,ua-calibrated=$d,ua-uncalibrated=$d"
  local secondary="ua-uncalibrated vs greedy,ua-calibrated vs ua-uncalibrated" figures=""
  [ -f "$VAR_OUT/second_variation" ] && second=$(cat "$VAR_OUT/second_variation")
  if [ -n "$second" ]; then
    arms+=",greedy@$second=$VAR_OUT/$second/study:greedy"
    arms+=",ua-calibrated@$second=$VAR_OUT/$second/study:ua-calibrated"
    secondary+=",ua-calibrated@$second vs greedy@$second"
    figures="ua-calibrated@$second vs greedy@$second"  # its gain per task, beside the primary's
  fi
  # variations.json: every preset and magnitude; a studied variation's m = 1 entry is its own
  # study run (its first 30 seeds are the degradation's)
  local specs="nominal@0=$OUT/study,"
  for p in "${PRESETS[@]}"; do
    for m in "${MAGNITUDES[@]}"; do
      if [ "$m" = 1 ] && [ -d "$VAR_OUT/$p/study" ]; then
        specs+="$p@1=$VAR_OUT/$p/study,"
      else
        specs+="$p@$m=$VAR_OUT/degradation/$p@$m,"
      fi
    done
  done
  run "$U" study write_shipped=true "arms=[$arms]" "secondary=[$secondary]" "gain_figures=[$figures]" \
    temperatures="$(CAL="$CAL/distractors" winner_temperatures)" \
    out="$RESULTS/distractors/study.json" "variations=[${specs%,}]" \
    "variation_comparisons=[ua-calibrated vs greedy,ua-uncalibrated vs greedy,ua-calibrated vs ua-uncalibrated]" \
    variations_out="$RESULTS/variations.json"
}

TUNED=$OUT/tune
TUNED_STUDY=$OUT/tuned_study
TUNED_SEEDS=(seed_offset=150 split=test)

stage_tune() {
  run "$U" tune write_shipped=true checkpoint="$CKPT" temperatures="$CAL/temperatures.json" "tasks=$(kept_tasks)" \
    seed_offset=2000 "looks=[20,40,60,80]" alpha=0.1 guard_alpha=0.05 \
    "max_keyframes_per_task=$CUTS" workers="$WORKERS" out="$TUNED"
}

stage_tune_freeze() {
  # only a finished tuning: every task decided (tune.json is written when the races are done)
  py "import json,sys; d=json.load(open(sys.argv[1]))
kept=sys.argv[2].strip('[]').split(',')
assert sorted(d['tasks']) == sorted(kept), f'tune.json decides {sorted(d[\"tasks\"])}, not {kept}'" \
    "$TUNED/tune.json" "$(kept_tasks)"
  mkdir -p "$CAL"
  cp "$TUNED/profile.json" "$CAL/profile.json"
}

stage_tuned_study() {
  [ -f "$CAL/profile.json" ] || { echo "no $CAL/profile.json: run tune_freeze" >&2; exit 1; }
  local args=(checkpoint="$CKPT" temperatures="$CAL/temperatures.json" profile="$CAL/profile.json"
    "tasks=$(kept_tasks)" "${TUNED_SEEDS[@]}" "${POOL[@]}" out="$TUNED_STUDY")
  # the secondaries' 100 seeds first, every arm in one branching run; then the primary's 200
  run "$U" evaluate "${args[@]}" episodes=100 "strategies=[greedy,ua-calibrated,ua-uncalibrated]"
  run "$U" evaluate "${args[@]}" episodes=200 "strategies=[greedy,ua-calibrated]"
}

stage_tuned_global() {
  run "$U" evaluate checkpoint="$CKPT" temperatures="$CAL/temperatures.json" \
    selector_file="$CAL/selector.json" "tasks=$(kept_tasks)" "${TUNED_SEEDS[@]}" episodes=100 \
    "strategies=[ua-calibrated]" "${POOL[@]}" out="$OUT/tuned_global"
}

# The success predictor with its settings chosen by cross-validation on calib rollouts, judged
# on the global arm's test episodes (the same ua-calibrated policy; docs/study-plan.md "Changes")
stage_failure_cv() {
  run "$U" failure calib="$OUT/calib" test="$OUT/tuned_global" out="$OUT/failure_cv" \
    selective_risk=max cv_folds=5 "cv_C=[0.1,1.0,10.0]" "cv_weightings=[keyframe,episode]"
  mkdir -p "$RESULTS"
  cp "$OUT/failure_cv/uncertainty.json" "$RESULTS/uncertainty_cv.json"
}

stage_tuned_report() {
  run "$U" study write_shipped=true \
    "arms=[greedy=$TUNED_STUDY:greedy,tuned=$TUNED_STUDY:ua-calibrated,tuned-uncalibrated=$TUNED_STUDY:ua-uncalibrated,global=$OUT/tuned_global:ua-calibrated]" \
    "primary=[tuned vs greedy]" "secondary=[tuned vs global,tuned vs tuned-uncalibrated]" \
    secondary_seeds=100 profile="$CAL/profile.json" out="$RESULTS/tuned_study.json"
}

# The fourth study (docs/study-plan.md, "calibration of an over-confident policy").
OC_RUN=${OC_RUN:-runs/overconfident}
OC=${OC:-checkpoints/overconfident}
OC_OUT=$OUT/overconfident
OC_STEPS=${OC_STEPS:-6000}

stage_oc_train() {
  # the ten-task model fine-tuned on 10 train demos per task, no augmentation, a snapshot every
  # 300 steps; resumes from its last checkpoint
  local snaps
  snaps=$(py "import sys; n=int(sys.argv[1]); print('[' + ','.join(f'{k * 300 / n:.6g}' for k in range(1, n // 300)) + ']')" "$OC_STEPS")
  run "$U" train init="$CKPT" "tasks=[all]" episodes_per_task=10 augment=false bf16=false lr=5e-4 \
    lr_schedule=constant steps="$OC_STEPS" "snapshots=$snaps" val_every=300 checkpoint_every=25 \
    threads=2 progress=false out="$OC_RUN" resume=true
}

stage_oc_calibrate() {
  # every snapshot's temperatures (shared and per head), the T-vs-training table and figure
  run "$BIN/python" scripts/regimes.py --finetune "$OC_RUN" --finetune-from "$STEPS"
}

stage_oc_choose() {
  # the plan's rule: the first snapshot with shared T > 1.5 on at least 4 of the 8 study tasks
  local chosen
  mapfile -t chosen < <(py "import json,sys
ps=[p for p in json.load(open(sys.argv[1]))['policies'] if p['run'] == 'fine-tune']
ok=[p for p in sorted(ps, key=lambda p: p['training_steps'])
    if p['calibration']['tasks_above']['count'] >= 4]
assert ok, 'no snapshot has T > 1.5 on 4 of the 8 study tasks yet: train on (oc_train)'
print(ok[0]['checkpoint']); print(ok[0]['name'])" "$RESULTS/regimes.json")
  mkdir -p "$OC/calibration"
  [ -f "$OC/policy.pt" ] || cp "${chosen[0]}" "$OC/policy.pt"
  # its shared temperatures are the ones fitted when it was chosen (oc_calibrate's folder)
  [ -f "$OC/calibration/temperatures.json" ] ||
    cp "$OUT/regimes/${chosen[1]}/shared/"* "$OC/calibration/"
  [ -f "$OC/calibration/per_head/temperatures.json" ] ||
    run "$U" calibrate write_shipped=true checkpoint="$OC/policy.pt" per_head=true plots=false \
      out="$OC/calibration/per_head"
  echo "chosen: ${chosen[1]} -> $OC/policy.pt; run oc_calibrate again to add its per-head T" >&2
}

# A new policy's selector, chosen as the first study chose it on calib data only: the offline
# sweep into <folder>/calibration/selector.json (kept once made), then the online check on 20
# calib seeds per task from <seed offset>. Its study: the three arms on test seeds 2,000,400-499.
# Args: the policy's folder, its output folder, the online check's seed offset.
select_policy() {
  local dir=$1 out=$2 offset=$3
  [ -f "$dir/calibration/selector.json" ] || run "$U" sweep write_shipped=true \
    checkpoint="$dir/policy.pt" "tasks=$(kept_tasks)" "taus=[1.5,2,3,5]" "search_sizes=[10,20]" \
    "betas=[0.3,0.5]" "region_thresholds=[0.05]" released=true \
    "temperature_modes=[shared,per_head]" out="$dir/calibration/selector.json"
  run "$U" online-check write_shipped=true checkpoint="$dir/policy.pt" \
    selector_file="$dir/calibration/selector.json" temperatures="$dir/calibration/temperatures.json" \
    per_head_temperatures="$dir/calibration/per_head/temperatures.json" "tasks=$(kept_tasks)" \
    seed_offset="$offset" workers="$WORKERS" max_keyframes_per_task="$CUTS" out="$out/online_check"
}

study_policy() {
  local dir=$1 out=$2
  run "$U" evaluate checkpoint="$dir/policy.pt" selector_file="$dir/calibration/selector.json" \
    temperatures="$(CAL="$dir/calibration" winner_temperatures)" "tasks=$(kept_tasks)" \
    seed_offset=400 episodes=100 "strategies=[greedy,ua-uncalibrated,ua-calibrated]" \
    "${POOL[@]}" out="$out/study"
}

stage_oc_select() {
  select_policy "$OC" "$OC_OUT" 600  # calib seeds 1,000,600-619
}

stage_oc_study() {
  study_policy "$OC" "$OC_OUT"
}

stage_oc_report() {
  run "$U" study write_shipped=true \
    "arms=[greedy=$OC_OUT/study,ua-calibrated=$OC_OUT/study,ua-uncalibrated=$OC_OUT/study]" \
    "primary=[ua-calibrated vs ua-uncalibrated]" "secondary=[ua-calibrated vs greedy]" \
    temperatures="$(CAL="$OC/calibration" winner_temperatures)" out="$RESULTS/overconfident_study.json"
}

# The fifth study (docs/study-plan.md, "a longer-trained model").
LONG_RUN=${LONG_RUN:-runs/ten_task_long}
LONG_STEPS=${LONG_STEPS:-12000}

stage_long_demos() {
  # the seeds of the ten-task run's manifest (a seed it skipped is not tried again); the
  # episodes already in data/demos are kept. Two processes on disjoint tasks (the manifest is
  # written under a lock), split so that each records about half (~50 min on one core, 2026-12-24)
  local pids=() rc=0 p g
  for g in "[StackPyramid-v1,PlugCharger-v1,LiftPegUpright-v1,PickCube-v1,PullCube-v1]" \
    "[PegInsertionSide-v1,PullCubeTool-v1,StackCube-v1,PlaceSphere-v1,PushCube-v1]"; do
    run "$U" demos "tasks=$g" split=train episodes=80 reference_manifest="$MANIFEST" \
      progress=false &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p" || rc=$?; done
  return "$rc"
}

stage_long_train() {
  # its training state is the ten-task run's final one (CKPT's folder: step 6,000, its logs);
  # resume=true with more steps adds a second cosine cycle with the first's settings
  local from
  from=$(dirname "$CKPT")
  # the run's own 80 train demos per task, not a subset (a later stage may have made fewer)
  py "import json,sys
m=json.load(open(sys.argv[1]))['tasks']; want=json.load(open(sys.argv[2]))['tasks']
short={t: m.get(t, {}).get('splits', {}).get('train', {}).get('summary', {}).get('kept', 0)
       for t in want}
short={t: n for t, n in short.items() if n < 80}
assert not short, f'train demos per task {short}, the run had 80: run long_demos first'" \
    "${DEMOS:-data/demos}/manifest.json" "$MANIFEST"
  if [ ! -f "$LONG_RUN/checkpoint.pt" ]; then
    # a fresh checkout has no runs/: it resumes from the state long_keep committed, if any
    [ ! -f "$LONG_KEEP/checkpoint.pt" ] || from=$LONG_KEEP
    mkdir -p "$LONG_RUN"
    cp "$from/checkpoint.pt" "$LONG_RUN/checkpoint.pt"
    [ ! -d "$from/logs" ] || cp -r "$from/logs" "$LONG_RUN/logs"
    [ "$from" != "$LONG_KEEP" ] || find "$LONG_KEEP" -maxdepth 1 -name 'policy_step*.pt' \
      -exec cp {} "$LONG_RUN/" \;
    [ "$from" != "$LONG_KEEP" ] || [ ! -f "$LONG_KEEP/demo_regenerations.jsonl" ] ||
      cp "$LONG_KEEP/demo_regenerations.jsonl" "$LONG_RUN/"
  fi
  stage_long_record
  run "$U" train resume=true steps="$LONG_STEPS" lr=5e-4 lr_schedule=cosine warmup=200 \
    augment=true bf16=false "snapshots=[$(py "print(9000 / int('$LONG_STEPS'))")]" val_every=250 \
    checkpoint_every=50 threads=2 progress=false out="$LONG_RUN"
}

# Which train demos each stretch of the run saw: long_demos makes them again in every fresh
# checkout, and the expert's outcome can differ between machines (on the AMD EPYC VMs of
# 2026-12-24/25 every remaking lost the same 5 of the reference's 800 seeds to expert failures,
# PlaceSphere-v1 1, 65, 144, 147 and StackPyramid-v1 41, and kept the next seeds instead). One
# line per regeneration in the run's demo_regenerations.jsonl (kept with its state by
# long_keep): the run's step when it was recorded and the kept seeds that differ from the
# reference manifest's.
stage_long_record() {
  py "import datetime, hashlib, json, sys, torch
demos, ref, out, ckpt = sys.argv[1:]
kept = {t: v['splits']['train']['kept'] for t, v in sorted(json.load(open(demos))['tasks'].items())
        if 'train' in v['splits']}
want = json.load(open(ref))['tasks']
fp = hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()
try:
    lines = [json.loads(x) for x in open(out) if x.strip()]
except FileNotFoundError:
    lines = []
if lines and lines[-1]['fingerprint'] == fp:
    sys.exit(0)  # the same regeneration (a restart within a session)
diff = {}
for t, w in sorted(want.items()):
    here, there = set(kept.get(t, {})), set(w['splits']['train']['kept'])
    if here != there:
        diff[t] = {'here_only': sorted(here - there, key=int),
                   'reference_only': sorted(there - here, key=int)}
line = {'recorded_at': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
        'run_step': torch.load(ckpt, map_location='cpu', weights_only=False)['step'],
        'episodes': sum(len(v) for v in kept.values()), 'differs_from_reference': diff,
        'fingerprint': fp}
open(out, 'a').write(json.dumps(line) + chr(10))
print('long_record:', len(diff), 'tasks differ from the reference demos', diff, file=sys.stderr)" \
    "${DEMOS:-data/demos}/manifest.json" "$MANIFEST" "$LONG_RUN/demo_regenerations.jsonl" \
    "$LONG_RUN/checkpoint.pt"
}

# Where git keeps the run's state (runs/ is ignored): see long_keep.
LONG_KEEP=${LONG_KEEP:-checkpoints/ten_task_long/run_state}

# The run's state (checkpoint, logs, snapshots) copied where git tracks it, to be committed: a
# session's checkout may be made afresh from the repository, and runs/ is not in it. long_train
# resumes from this copy when its run folder has no checkpoint. The copy is safe while training
# runs: the trainer replaces checkpoint.pt atomically.
stage_long_keep() {
  if [ ! -f "$LONG_RUN/checkpoint.pt" ]; then
    echo "long_keep: no $LONG_RUN/checkpoint.pt: run long_train first" >&2
    exit 2
  fi
  mkdir -p "$LONG_KEEP"
  cp "$LONG_RUN/checkpoint.pt" "$LONG_KEEP/.checkpoint.pt.tmp"
  mv "$LONG_KEEP/.checkpoint.pt.tmp" "$LONG_KEEP/checkpoint.pt"
  if [ -d "$LONG_RUN/logs" ]; then
    rm -rf "$LONG_KEEP/logs"
    cp -r "$LONG_RUN/logs" "$LONG_KEEP/logs"
  fi
  [ ! -f "$LONG_RUN/demo_regenerations.jsonl" ] ||
    cp "$LONG_RUN/demo_regenerations.jsonl" "$LONG_KEEP/demo_regenerations.jsonl"
  # not the restart's export of its starting point: that is $CKPT (step $STEPS)
  find "$LONG_RUN" -maxdepth 1 -name 'policy_step*.pt' ! -name "policy_step$STEPS.pt" \
    -exec cp {} "$LONG_KEEP/" \;
  local step
  step=$(long_step "$LONG_KEEP/checkpoint.pt")
  # the finished run's policy too, so that long_choose needs no run folder (nor train demos)
  if [ -f "$LONG_RUN/policy.pt" ] && [ "$step" -ge "$LONG_STEPS" ]; then
    cp "$LONG_RUN/policy.pt" "$LONG_KEEP/policy.pt"
  fi
  echo "long_keep: step $step in $LONG_KEEP (commit it)" >&2
}

# the step of training state $1 (the script stops if it cannot be read)
long_step() {
  py "import sys, torch
print(torch.load(sys.argv[1], map_location='cpu', weights_only=False)['step'])" "$1"
}

LONG=${LONG:-checkpoints/ten_task_long}
LONG_OUT=$OUT/long
SIX_TASKS="[PickCube-v1,PushCube-v1,PullCube-v1,StackCube-v1,PlaceSphere-v1,LiftPegUpright-v1]"

stage_long_choose() {
  # the registered policy is the run's final one, whatever its validation says; in a fresh
  # checkout (no run folder) the state long_keep committed
  local state=$LONG_RUN
  [ -f "$LONG_RUN/checkpoint.pt" ] || state=$LONG_KEEP
  if [ ! -f "$state/checkpoint.pt" ]; then
    echo "long_choose: no $LONG_RUN/checkpoint.pt nor $LONG_KEEP/checkpoint.pt: run long_train" >&2
    exit 2
  fi
  local step
  step=$(long_step "$state/checkpoint.pt")
  if [ "$step" -lt "$LONG_STEPS" ]; then
    echo "$state/checkpoint.pt is at step $step of $LONG_STEPS: finish training first" \
      "(long_train)" >&2
    exit 1
  fi
  mkdir -p "$LONG/calibration"
  [ -f "$LONG/policy.pt" ] || cp "$state/policy.pt" "$LONG/policy.pt"
  [ -f "$LONG/policy_step9000.pt" ] || cp "$state/policy_step9000.pt" "$LONG/policy_step9000.pt"
  [ -f "$LONG/calibration/temperatures.json" ] ||
    run "$U" calibrate write_shipped=true checkpoint="$LONG/policy.pt" out="$LONG/calibration"
  [ -f "$LONG/calibration/per_head/temperatures.json" ] ||
    run "$U" calibrate write_shipped=true checkpoint="$LONG/policy.pt" per_head=true plots=false \
      out="$LONG/calibration/per_head"
}

stage_long_select() {
  select_policy "$LONG" "$LONG_OUT" 640  # calib seeds 1,000,640-659
}

stage_long_study() {
  study_policy "$LONG" "$LONG_OUT"
}

stage_long_base() {
  run "$U" evaluate checkpoint="$CKPT" selector_file=null temperatures="$CAL/temperatures.json" \
    "tasks=$(kept_tasks)" seed_offset=400 episodes=100 "strategies=[greedy]" "${POOL[@]}" \
    out="$LONG_OUT/base"
}

# greedy of checkpoint $1 (temperatures $2: recorded, unused by greedy) on the six-task model's
# six tasks and test seeds 2,000,000-049, every task cut at 10 keyframes -> $LONG_OUT/$3
default_run() {
  run "$U" evaluate checkpoint="$1" selector_file=null temperatures="$2" "tasks=$SIX_TASKS" \
    seed_offset=0 episodes=50 "strategies=[greedy]" collector.branching=true \
    "collector.workers=$WORKERS" collector.max_keyframes=10 progress=false out="$LONG_OUT/$3"
}

stage_long_default() {
  default_run "$LONG/policy.pt" "$LONG/calibration/temperatures.json" default
}

# beside the rule's 66.0 % (played on another machine): the 6,000-step model and the six-task
# model itself on the same seeds, played here
stage_long_default_base() {
  default_run "$CKPT" "$CAL/temperatures.json" default_base
}

# the six-task model (checkpoints/policy.pt when this study ran; the rule made the 12,000-step
# model the default, and the six-task model moved to checkpoints/six_task/)
stage_long_default_shipped() {
  default_run checkpoints/six_task/policy.pt checkpoints/six_task/calibration/temperatures.json \
    default_shipped
}

stage_long_report() {
  local S="$LONG_OUT/study"
  run "$U" study write_shipped=true across_policies=true \
    "arms=[greedy=$S,ua-calibrated=$S,ua-uncalibrated=$S,greedy-6000=$LONG_OUT/base:greedy]" \
    "primary=[ua-calibrated vs greedy]" \
    "secondary=[greedy vs greedy-6000,ua-calibrated vs ua-uncalibrated]" \
    temperatures="$(CAL="$LONG/calibration" winner_temperatures)" out="$RESULTS/long_study.json"
  # the default-checkpoint runs, paired on their 300 seeds: exploratory, no primary (the rule
  # itself is the 12,000-step model's mean against 66.0 %; these are reported beside it)
  local D="$LONG_OUT/default" B="$LONG_OUT/default_base" H="$LONG_OUT/default_shipped"
  run "$U" study write_shipped=true across_policies=true moves_baseline=null \
    "arms=[greedy-12000=$D:greedy,six-task=$H:greedy,greedy-6000=$B:greedy]" \
    "primary=[]" "secondary=[greedy-12000 vs six-task,greedy-12000 vs greedy-6000]" \
    out="$RESULTS/long_default.json"
}

ALL=(policy calib_demos calibrate sweep online screen calib_rollouts failure_calib study released
  quality report test_demos failure)
# The stages run from main, and main and exit are read as one line: a run takes hours, and bash
# reads a script as it goes, so an edit of this file during a run would otherwise be read from
# the old offset once the stages end.
main() {
  local s stages
  stages=("$@")
  [ ${#stages[@]} -gt 0 ] || stages=("${ALL[@]}")
  for s in "${stages[@]}"; do
    if ! declare -F "stage_$s" >/dev/null; then
      echo "unknown stage '$s'; stages: ${ALL[*]}; var_experts var_degradation var_choose" \
        "var_calib_demos var_calibrate var_sweep var_online var_study var_report;" \
        "tune tune_freeze tuned_study tuned_global tuned_report failure_cv;" \
        "oc_train oc_calibrate oc_choose oc_select oc_study oc_report;" \
        "long_demos long_train long_record long_keep long_choose long_select long_study long_base long_default" \
        "long_default_base long_default_shipped long_report" >&2
      exit 2
    fi
  done
  for s in "${stages[@]}"; do
    echo "== $s ($(date -u +%H:%M:%S))" >&2
    "stage_$s"
  done
}

main "$@"; exit
