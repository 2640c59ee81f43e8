import sys

from leader.main import add_args, identity, main
from zenform.nodes.program import program_main

sys.exit(program_main("leader", add_args, main, identity))
