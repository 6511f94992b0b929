"""``python -m drrreg ...`` runs the command line, as ``drrreg ...`` does."""

import sys

from .cli import main

sys.exit(main())
