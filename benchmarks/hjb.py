"""The primal on the paper's Segway grid: `python benchmarks/hjb.py` (= `densafe bench hjb`)."""

from __future__ import annotations

import sys

from densafe.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "hjb", *sys.argv[1:]]))
