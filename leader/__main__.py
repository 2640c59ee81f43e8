import sys

from zenform.cli import main

sys.exit(main(["leader", *sys.argv[1:]]))
