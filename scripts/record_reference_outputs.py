"""Record the shipped checkpoint's reference outputs (uatorchrl/studies/reference_outputs.py).

Usage and options: ``python scripts/record_reference_outputs.py --help``.
"""

import sys

from uatorchrl.studies.reference_outputs import main

if __name__ == "__main__":
    sys.exit(main())
