"""``python -m app.cli``: the ``exoworlds`` command line."""

import sys

from app.cli import main

sys.exit(main())
