"""Train a ForestTrav ensemble: `python scripts/train.py --data DIR --out RUN [...]` is `ftjax train ...`."""
import sys

from ftjax.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
