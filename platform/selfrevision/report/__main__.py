"""``python -m selfrevision.report RUN_DIR [--cards-per-group N]``: (re)build a run's report.html.

RUN_DIR is a local folder or an object-store URI (``s3://bucket/runs/NAME``). Exit 2 when it is
not a run directory.
"""

from __future__ import annotations

import argparse
import sys

from selfrevision.errors import ConfigError
from selfrevision.report import write_report
from selfrevision.report.page import DEFAULT_CARDS_PER_GROUP


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m selfrevision.report", description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a run directory: a local path or an object-store URI")
    parser.add_argument("--cards-per-group", type=int, default=DEFAULT_CARDS_PER_GROUP,
                        help="cards kept per filter group (e.g. per model, outcome and error reason)")
    args = parser.parse_args(argv)
    if args.cards_per_group < 1:
        print("report: --cards-per-group must be at least 1", file=sys.stderr)
        return 2
    try:
        path = write_report(args.run_dir, cards_per_group=args.cards_per_group)
    except (ValueError, ConfigError, FileNotFoundError) as exc:
        print(f"report: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
