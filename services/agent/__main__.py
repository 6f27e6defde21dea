import sys

from goalvlm.serve import main

raise SystemExit(main(["agent", *sys.argv[1:]]))
