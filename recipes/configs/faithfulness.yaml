# Expert replay faithfulness, seeds 0-19 of every task (docs/environment.md's table): the
# defaults. Keys: `uatorchrl faithfulness --help` (uatorchrl/config.py, FaithfulnessConfig).
{}
