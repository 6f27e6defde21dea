import sys

from goalvlm.serve import main

raise SystemExit(main(["mission", *sys.argv[1:]]))
