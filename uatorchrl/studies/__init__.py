"""Analyses of the studies' runs, as library code the scripts in ``scripts/`` drive.

* :mod:`~uatorchrl.studies.distractor_split`: seeds split by whether an episode touched a
  distractor, per arm;
* :mod:`~uatorchrl.studies.variation_tables`: the second study's Markdown tables;
* :mod:`~uatorchrl.studies.variation_experts`: the experts under each deployment variation (the
  second study's task rule);
* :mod:`~uatorchrl.studies.reference_outputs`: the shipped checkpoint's recorded outputs on a
  fixed synthetic input (what ``tests/test_shipped_checkpoint.py`` compares against).
"""
