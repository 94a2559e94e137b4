"""The second study's Markdown tables (uatorchrl/studies/variation_tables.py).

Usage and options: ``python scripts/variation_tables.py --help``.
"""

import sys

from uatorchrl.studies.variation_tables import main

if __name__ == "__main__":
    sys.exit(main())
