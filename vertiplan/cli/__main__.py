"""``python -m vertiplan.cli ...`` = the ``vertiplan`` console script."""

import sys

from vertiplan.cli import main

sys.exit(main())
