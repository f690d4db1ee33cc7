"""``python -m attclf.report RUN_DIR [--embed]``: the same as ``attclf report``."""

import sys

from attclf.cli import main

sys.exit(main(["report", *sys.argv[1:]]))
