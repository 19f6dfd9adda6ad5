"""``python -m falm_monitor ...`` is the ``falm`` command."""

import sys

from .cli import main

sys.exit(main())
