import sys

from agent.main import add_args, identity, main
from zenform.nodes.program import program_main

sys.exit(program_main("agent", add_args, main, identity))
