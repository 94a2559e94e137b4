# The study of `uatorchrl evaluate out=outputs/study` (the shipped checkpoint, docs/study-plan.md's
# rule): the primary comparison ua-calibrated vs greedy, the secondary ones Holm-corrected.
# Keys, types and defaults: `uatorchrl study --help` (uatorchrl/config.py, StudyConfig). The
# released setting is its own evaluate run: add "released=outputs/released:ua-calibrated" to
# arms and "released vs greedy" to secondary.
arms:
  - greedy=outputs/study
  - ua-calibrated=outputs/study
  - ua-uncalibrated=outputs/study
primary:
  - ua-calibrated vs greedy
secondary:
  - ua-uncalibrated vs greedy
  - ua-calibrated vs ua-uncalibrated
temperatures: checkpoints/calibration/temperatures.json   # the shipped checkpoint's
out: outputs/report/study.json   # the shipped docs/results/ need write_shipped=true
