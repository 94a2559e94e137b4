"""Analyses of the studies' runs, as library code the commands and ``scripts/`` drive, apart
from running evaluations (:mod:`uatorchrl.evaluation`).

* :mod:`~uatorchrl.studies.study_report`: ``uatorchrl study``, paired comparisons of evaluation
  runs (``study.json``);
* :mod:`~uatorchrl.studies.failure_report`: ``uatorchrl failure``, failure prediction,
  selective deployment and conformal sets;
* :mod:`~uatorchrl.studies.move_directions`: where a selector moved the executed voxel;
* :mod:`~uatorchrl.studies.proxy_check`: does an offline score rank selectors as rollouts do;
* :mod:`~uatorchrl.studies.counterfactual_check`: the counterfactual one-keyframe score of the
  tuning's candidates;
* :mod:`~uatorchrl.studies.distractor_split`: seeds split by whether an episode touched a
  distractor, per arm;
* :mod:`~uatorchrl.studies.variation_tables`: the second study's Markdown tables;
* :mod:`~uatorchrl.studies.variation_experts`: the experts under each deployment variation (the
  second study's task rule);
* :mod:`~uatorchrl.studies.reference_outputs`: the shipped checkpoint's recorded outputs on a
  fixed synthetic input (what ``tests/test_shipped_checkpoint.py`` compares against).
"""
