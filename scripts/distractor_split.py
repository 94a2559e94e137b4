"""Seeds split by whether an episode touched a distractor (uatorchrl/studies/distractor_split.py).

Usage and options: ``python scripts/distractor_split.py --help``.
"""

import sys

from uatorchrl.studies.distractor_split import main

if __name__ == "__main__":
    sys.exit(main())
