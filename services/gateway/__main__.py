"""``python -m services.gateway [--config FILE]`` (same as ``goalvlm serve gateway``)."""

import sys

from goalvlm.serve import main

raise SystemExit(main(["gateway", *sys.argv[1:]]))
