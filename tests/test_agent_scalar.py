"""The agent on control.py's scalar path: its held commands (an agent slower
than the physics) carry the scalar freeze state."""

import numpy as np

from tests.conftest import small_raw
from zenform.config.scenario import parse_scenario
from zenform.config.settings import RunSettings
from zenform.law.control import FreezeState1
from zenform.nodes.inproc import run_inproc
from zenform.outputs.recording import load_record


def test_lockstep_agents_at_half_rate_hold_their_commands(tmp_path):
    sc = parse_scenario(small_raw(n=3, duration=3.0, obstacles=[[-2.0, 0.0], [-4.0, 2.0]]))
    world = run_inproc(sc, RunSettings(mode="lockstep", control_rate=50.0), tmp_path)
    tr, bad = load_record(tmp_path)
    assert bad == 0 and world.step_timeouts == 0
    assert tr.frozen.any()  # the freeze clock ran
    # every odd step re-sends the command of the step before, frozen flag included
    odd = np.arange(1, tr.t.shape[0], 2)
    assert np.array_equal(tr.v[odd], tr.v[odd - 1]) and np.array_equal(tr.w[odd], tr.w[odd - 1])
    assert np.array_equal(tr.frozen[odd], tr.frozen[odd - 1])
    # a held command carries the reference of the command it holds, frozen or
    # live (not (0, 0, 0): the recorded reference does not jump between updates)
    held = tr.frozen[odd]
    assert held.any() and (~held).any()
    assert np.array_equal(tr.desired[odd], tr.desired[odd - 1])


def test_the_scalar_freeze_state_starts_unfrozen():
    s = FreezeState1()
    assert s.frozen is False and s.held == (0.0, 0.0, 0.0) and s.t_refresh == -np.inf
