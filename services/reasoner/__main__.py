"""``python -m services.reasoner [--host H] [--port N] [--config FILE]`` (same as ``goalvlm serve reasoner``)."""

import sys

from goalvlm.serve import main

raise SystemExit(main(["reasoner", *sys.argv[1:]]))
