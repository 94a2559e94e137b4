"""The experts under each deployment variation (uatorchrl/studies/variation_experts.py).

Usage and options: ``python scripts/variation_experts.py --help``.
"""

import sys

from uatorchrl.studies.variation_experts import main

if __name__ == "__main__":
    sys.exit(main())
