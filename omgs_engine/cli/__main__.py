"""``python -m omgs_engine.cli``: the ``omgs`` command."""

import sys

from . import main

sys.exit(main())
