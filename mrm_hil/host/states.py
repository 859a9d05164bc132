"""A session's states and the one table of the transitions between them.

    init -> discovering -> homing -> enabling -> running <-> (holding) -> stopping -> stopped
                                                                                   -> faulted

A stop can begin from every state after init (a refusal in set-up, a fault, a stop request, the
duration); only a stop ends in stopped; any state may end in faulted (a failure the cycle cannot
handle, a bus that carries nothing).
"""

from __future__ import annotations

from enum import Enum


class SessionState(str, Enum):
    init = "init"
    discovering = "discovering"
    homing = "homing"
    enabling = "enabling"
    running = "running"
    holding = "holding"
    stopping = "stopping"
    stopped = "stopped"
    faulted = "faulted"


_S = SessionState
TRANSITIONS: dict[SessionState, frozenset[SessionState]] = {
    _S.init: frozenset({_S.discovering, _S.faulted}),
    _S.discovering: frozenset({_S.homing, _S.stopping, _S.faulted}),
    _S.homing: frozenset({_S.enabling, _S.stopping, _S.faulted}),
    _S.enabling: frozenset({_S.running, _S.stopping, _S.faulted}),
    _S.running: frozenset({_S.holding, _S.stopping, _S.faulted}),
    _S.holding: frozenset({_S.stopping, _S.faulted}),
    _S.stopping: frozenset({_S.stopped, _S.faulted}),
    _S.stopped: frozenset({_S.faulted}),  # a failure after the stop (the log's close) still says so
    _S.faulted: frozenset({_S.faulted}),
}
SETUP_STATES = (_S.discovering, _S.homing, _S.enabling)  # before the run: the brakes may never have opened
RUNNING_STATES = (_S.running, _S.holding)
ENDED_STATES = (_S.stopped, _S.faulted)
