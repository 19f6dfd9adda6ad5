"""``python -m falm_monitor.config [FILE]``: write the documented parameter file."""

import argparse
import sys
from pathlib import Path

from .files import HEADER, documented_yaml


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m falm_monitor.config",
        description="Write the ROS 2 parameter file with every parameter of the schema, its "
                    "default, unit, range and help (config/monitor.yaml is written this way).")
    p.add_argument("file", nargs="?", type=Path,
                   help="where to write it (e.g. config/monitor.yaml); '-' or none: stdout")
    args = p.parse_args(argv)
    text = documented_yaml(header=HEADER)
    if args.file is None or str(args.file) == "-":
        sys.stdout.write(text)
        return 0
    try:
        args.file.write_text(text, encoding="utf-8")
    except OSError as err:
        print(f"python -m falm_monitor.config: cannot write {args.file}: "
              f"{err.strerror or err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
