import sys

from launch.cli import main

sys.exit(main(["run", *sys.argv[1:]]))
