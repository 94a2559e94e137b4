site_name: uatorchrl
site_description: Uncertainty-aware deployment of pre-trained voxel policies with TorchRL
docs_dir: docs
site_dir: outputs/site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - User guide: user-guide.md
  - Results in one page: results-summary.md
  - Results:
      - The studies: results.md
      - Ten-task study: studies/ten-task.md
      - Under distractors: studies/distractors.md
      - Tuned per task: studies/tuned.md
      - An over-confident policy: studies/overconfident.md
      - A longer-trained model: studies/long.md
      - Six-task study: studies/six-task.md
      - Temperatures per policy: results/regimes.md
      - Where and when they ran: studies/provenance.md
  - Study plan: study-plan.md
  - Failure prediction: uncertainty.md
  - Model card: model-card.md
  - Environment: environment.md
  - Performance: performance.md
  - API reference:
      - Modules: api/modules.md
      - Policy and profiles: api/policy.md
      - Calibration: api/calibration.md
      - Evaluation: api/evaluation.md
      - Environments: api/envs.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            # the docstrings document related parameters together ("tau, distance: ..."),
            # which griffe's Google parser reads as one unknown parameter
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
hooks:
  - docs/site_hooks.py
markdown_extensions:
  - admonition
  - tables
  - pymdownx.superfences
  - toc:
      permalink: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
