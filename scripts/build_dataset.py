"""Wrapper for `emma-build-dataset` when the console script is not on PATH:

python scripts/build_dataset.py --data_dir=<RLDS folder> --root=outputs/datasets/bridge_emma
"""

import sys

from lerobot_emma.convert.cli import main

if __name__ == "__main__":
    sys.exit(main())
