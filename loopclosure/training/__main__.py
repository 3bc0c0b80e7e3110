"""``python -m loopclosure.training CONFIG``: the entry point torchrun launches (one process per rank)."""

import sys

from loopclosure.training.runner import train

if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m loopclosure.training CONFIG.yaml  (or: torchrun ... -m loopclosure.training CONFIG)")
    train(sys.argv[1])
