"""Ship a finished ``hiem-reproduce`` run as a pretrained agent: ``hiem_sb3/pretrained/NAME.zip`` and ``NAME.json``.

    python examples/ship_pretrained.py --out runs/paper_budget --method hiem --seed 0 --name hiem-apartment

The manifest holds the run's figures on its fixed episodes and the agent's on unseen ones
(:func:`hiem_sb3.reproduce.shipping.ship_run`).
"""

from __future__ import annotations

import argparse
import json
import sys

from hiem_sb3.pretrained import PRETRAINED_DIR
from hiem_sb3.reproduce.shipping import UNSEEN_SEED, ship_run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="the hiem-reproduce --out folder")
    parser.add_argument("--method", default="hiem", help="the row to ship (default: hiem)")
    parser.add_argument("--seed", type=int, default=0, help="the run's seed")
    parser.add_argument("--name", required=True, help="the agent's name, e.g. hiem-apartment")
    parser.add_argument("--unseen", type=int, default=100, help="unseen episodes to check it on")
    parser.add_argument("--unseen-seed", type=int, default=UNSEEN_SEED, help="seed of their draw")
    parser.add_argument("--to", default=str(PRETRAINED_DIR), help="where to write (default: the package's)")
    args = parser.parse_args(argv)
    try:
        manifest = ship_run(args.out, args.method, args.seed, args.name, args.unseen, args.unseen_seed, args.to)
    except ValueError as e:
        parser.error(str(e))
    print(json.dumps(manifest["results"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
