import sys

from worldsim.main import RUNTIME, add_args, identity, main
from zenform.nodes.program import program_main

sys.exit(program_main("worldsim", add_args, main, identity, runtime=RUNTIME))
