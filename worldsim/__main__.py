import sys

from zenform.cli import main

sys.exit(main(["worldsim", *sys.argv[1:]]))
