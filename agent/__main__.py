import sys

from zenform.cli import main

sys.exit(main(["agent", *sys.argv[1:]]))
