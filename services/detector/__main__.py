"""``python -m services.detector [--host H] [--port N] [--config FILE]`` (same as ``goalvlm serve detector``)."""

import sys

from goalvlm.serve import main

raise SystemExit(main(["detector", *sys.argv[1:]]))
