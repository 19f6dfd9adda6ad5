"""``python -m falm_monitor ...`` is the ``falm`` command."""

import os
import sys

# `python -m` puts the working folder first on sys.path: a numpy.py or ctypes.py there
# would be what the command (and every worker given this path) imports. It goes before
# any import, unless it is the folder this package itself is found in (a source tree).
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if sys.path and os.path.abspath(sys.path[0] or os.curdir) == os.getcwd() != _ROOT:
    del sys.path[0]

from .cli import main  # noqa: E402  (after the path is made safe)

sys.exit(main())
