import sys

from zenform.cli import main

sys.exit(main(["run", *sys.argv[1:]]))
