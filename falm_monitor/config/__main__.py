"""``python -m falm_monitor.config FILE``: write the documented parameter file."""

import sys
from pathlib import Path

from .files import HEADER, documented_yaml

if len(sys.argv) != 2:
    sys.exit("usage: python -m falm_monitor.config FILE (e.g. config/monitor.yaml)")
Path(sys.argv[1]).write_text(documented_yaml(header=HEADER), encoding="utf-8")
