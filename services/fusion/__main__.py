import sys

from goalvlm.serve import main

raise SystemExit(main(["fusion", *sys.argv[1:]]))
