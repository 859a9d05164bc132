"""The emulated joint modules' state: one numpy array per field, one index per module.

The compiled cycle (emulator/cycle.py) reads and writes these arrays directly; EmulatedArm's
Python (requests, the fault layer's module faults) sees one module through a Module, whose
attributes are views of its index. One store.
"""

from __future__ import annotations

import numpy as np

from mrm_hil.field_rows import FieldRows
from mrm_hil.protocol.types import DriveState as ModuleState

_STATES = tuple(ModuleState(v) for v in range(max(ModuleState) + 1))

NO_TIME_NS = np.iinfo(np.int64).min  # last_cmd_ns before the first command (None in Python)
NO_COUNTER = -1  # last_cmd_counter before the first command (None in Python)
NO_PAYLOAD = -1  # last_cmd_payload before the first command (payloads are 56-bit, never negative)

# field -> kind: how an element reads in Python ("none_ns"/"none_count": the sentinel above
# reads as None, None writes it). Integer and boolean fields are rows of ModuleArrays.ints,
# float fields rows of ModuleArrays.floats, in this order (the compiled cycle's row indices).
INT_FIELDS = {
    "node_id": "int",
    "timeout_ns": "int",
    "silence_ns": "int",  # command silence after which the module damps
    "heartbeat_timeout_ns": "int",
    "counts_per_rev": "int",
    "link_bits": "int",
    "link_zero": "int",
    "counter_offset": "int",
    "state": "state",
    "brake_engaged_cmd": "bool",
    "enable_bit": "bool",
    "torque_limited": "bool",
    "last_cmd_ns": "none_ns",
    "last_cmd_counter": "none_count",
    "last_cmd_payload": "int",  # data bytes 0..6 of the last accepted command, NO_PAYLOAD before it
    # arrival of the last accepted command (last_cmd_ns also restarts at ENABLE: the timeout runs
    # from there): what the counter rules measure silence from
    "accepted_cmd_ns": "none_ns",
    "last_heartbeat_ns": "none_ns",  # arrival of the last valid HOST_HEARTBEAT
    "homed": "bool",
    "fault_code": "int",
    "command_timeout": "bool",
    "rejected_commands": "int",
    "status_counter": "int",
    "next_status_ns": "int",
    # the (state, fault_code, flags) of the last STATUS frame, -1 before the first
    "status_key_state": "int",
    "status_key_fault": "int",
    "status_key_flags": "int",
    # the link encoder's injected fault (emulator/faults.py): 0 none, 1 frozen at link_stuck_count,
    # 2 frozen from this answer on (the cycle writes the count it reads into link_stuck_count)
    "link_stuck": "int",
    "link_stuck_count": "int",
}
FLOAT_FIELDS = {
    "silence_damping": "float",  # motor side, N*m*s/rad of theta_m_d
    "limit_nm": "float",
    "speed_limit_rad_s": "float",  # link side: faults the module above it while ENABLED
    "torque_nm": "float",
    "link_jump_rad": "float",  # added to the link angle its encoder reads (an injected encoder jump)
}
ROW = {name: k for k, name in enumerate(INT_FIELDS)} | {name: k for k, name in enumerate(FLOAT_FIELDS)}


class ModuleArrays(FieldRows):
    """Every module's state: ints[row, i] and floats[row, i] (rows: INT_FIELDS, FLOAT_FIELDS),
    each field also an attribute (a view of its row)."""

    def __init__(self, n: int):
        super().__init__(n, INT_FIELDS, FLOAT_FIELDS)
        self.state[:] = int(ModuleState.DISABLED)
        self.brake_engaged_cmd[:] = 1
        self.last_cmd_ns[:] = NO_TIME_NS
        self.last_cmd_counter[:] = NO_COUNTER
        self.last_cmd_payload[:] = NO_PAYLOAD
        self.accepted_cmd_ns[:] = NO_TIME_NS
        self.last_heartbeat_ns[:] = NO_TIME_NS
        self.status_key_state[:] = -1
        self.status_key_fault[:] = -1
        self.status_key_flags[:] = -1


def _view(name: str, kind: str) -> property:
    def get(self):
        v = getattr(self._a, name)[self._i]
        if kind == "float":
            return float(v)
        if kind == "bool":
            return bool(v)
        if kind == "state":
            return _STATES[v]
        if kind == "none_ns":
            return None if v == NO_TIME_NS else int(v)
        if kind == "none_count":
            return None if v == NO_COUNTER else int(v)
        return int(v)

    def put(self, value) -> None:
        if value is None:
            value = NO_TIME_NS if kind == "none_ns" else NO_COUNTER
        getattr(self._a, name)[self._i] = value

    return property(get, put)


class Module:
    """One module of a ModuleArrays, attribute by attribute (the Python paths' view)."""

    __slots__ = ("_a", "_i")

    def __init__(self, arrays: ModuleArrays, i: int):
        self._a = arrays
        self._i = i

    @property
    def last_status_key(self) -> tuple:
        a, i = self._a, self._i
        state = int(a.status_key_state[i])
        return () if state < 0 else (_STATES[state], int(a.status_key_fault[i]), int(a.status_key_flags[i]))

    @last_status_key.setter
    def last_status_key(self, key: tuple) -> None:
        a, i = self._a, self._i
        a.status_key_state[i], a.status_key_fault[i], a.status_key_flags[i] = (int(v) for v in key) if key else (-1, -1, -1)

    def fail(self, code: int) -> None:
        self.state = ModuleState.FAULT
        self.fault_code = code
        self.brake_engaged_cmd = True
        self.enable_bit = False
        self.torque_nm = 0.0


for _name, _kind in (INT_FIELDS | FLOAT_FIELDS).items():
    if not _name.startswith("status_key_"):
        setattr(Module, _name, _view(_name, _kind))
