"""A session's states change along one table (mrm_hil/host/states.py): every change a session
makes goes through PhaseMachine.go, which refuses a change the table does not hold."""

from __future__ import annotations

import pytest

from mrm_hil.fault_specs import parse_fault
from mrm_hil.host.session import Session, SessionOptions
from mrm_hil.host.states import ENDED_STATES, TRANSITIONS, SessionState
from mrm_hil.log import open_log


def test_the_table_names_every_state_and_only_a_stop_ends_in_stopped():
    assert set(TRANSITIONS) == set(SessionState)
    assert all(SessionState.faulted in targets for targets in TRANSITIONS.values())
    assert [s for s, targets in TRANSITIONS.items() if SessionState.stopped in targets] == [SessionState.stopping]
    for ended in ENDED_STATES:
        assert TRANSITIONS[ended] <= {SessionState.faulted}


def test_a_change_the_table_does_not_hold_is_refused(mrm2, channel):
    session = Session(mrm2.with_overrides(bus={"channel": channel}), SessionOptions(controller="pd", lockstep=True))
    with pytest.raises(RuntimeError, match="no transition from init to running"):
        session.phases.go(SessionState.running)
    assert session.state is SessionState.init


@pytest.mark.parametrize("faults", [(), ("module-fault:at=0.3,joint=2,code=4",)])
def test_a_sessions_logged_states_follow_the_table(mrm2, channel, tmp_path, faults):
    path = tmp_path / "states.mcap"
    options = SessionOptions(controller="pd", duration_s=0.6, lockstep=True, log_path=path,
                             faults=tuple(parse_fault(f) for f in faults))
    result = Session(mrm2.with_overrides(bus={"channel": channel}), options).run()
    states = [SessionState.init] + [SessionState(e["state"]) for e in open_log(path).messages("/events")
                                    if e["kind"] == "state"]
    assert states[-1] is result.state and result.state is (SessionState.faulted if faults else SessionState.stopped)
    assert all(b in TRANSITIONS[a] for a, b in zip(states, states[1:])), states
