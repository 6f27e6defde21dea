import sys

from goalvlm.serve import main

raise SystemExit(main(["sim", *sys.argv[1:]]))
