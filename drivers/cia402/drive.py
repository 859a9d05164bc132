"""An emulated CiA 402 servo drive with a load-side encoder, as a CANopen device on the bus: frames
in, frames out, no I/O of its own (the emulator or a test carries them).

python canopen's LocalNode holds its object dictionary (from the EDS) and answers SDO requests;
what a LocalNode does not do, this does: NMT (boot-up, pre-operational, operational, stopped), the
CiA 402 state machine on the controlword (statemachine.py), RPDOs applied at the next SYNC
(synchronous transmission types) or on arrival (254/255), TPDOs sent on SYNC, every n-th SYNC for
type n, only while operational, and its heartbeat at the producer heartbeat time (0x1017, on the
time the caller gives: lock-step stays deterministic). The measured values (0x6064 position,
0x606C velocity, 0x60E4:01 load-side position, 0x6077 torque) come from the caller
(`set_measurements`); the torque the drive applies is `applied_torque_nm`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError

from . import statemachine as sm

DEFAULT_EDS = Path(str(resources.files(__package__).joinpath("mrm-hil-drive.eds")))
NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
CYCLIC_SYNCHRONOUS_TORQUE = 10
_LIVE = {(0x6041, 0), (0x6061, 0), (0x6064, 0), (0x606C, 0), (0x6077, 0), (0x60E4, 1), (0x603F, 0), (0x1001, 0)}


class _Outbox:
    """The network a LocalNode sends through: it keeps the frames for the caller to send."""

    def __init__(self):
        self.frames: list[tuple[int, bytes]] = []

    def send_message(self, can_id, data, remote=False) -> None:
        self.frames.append((int(can_id), bytes(data)))

    def send_periodic(self, can_id, data, period, remote=False):
        return _NoTask()  # the drive sends its heartbeat itself, on the caller's time

    def subscribe(self, can_id, callback) -> None:
        pass

    def unsubscribe(self, can_id, callback=None) -> None:
        pass

    def take(self) -> list[tuple[int, bytes]]:
        frames, self.frames = self.frames, []
        return frames


class _NoTask:
    def stop(self) -> None:
        pass

    def update(self, data) -> None:
        pass


class EmulatedDrive:
    def __init__(self, node_id: int, eds: str | Path = DEFAULT_EDS):
        self.node_id = node_id
        self.node = canopen.LocalNode(node_id, str(eds))
        self._outbox = _Outbox()
        self.node.associate_network(self._outbox)
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._written)
        self.nmt_state = NMT_INITIALISING
        self.state = sm.S.NOT_READY_TO_SWITCH_ON
        self.controlword = self.error_code = 0
        # what the drive measures (set_measurements): increments, increments/s, per mille
        self.position_inc = self.load_position_inc = self.velocity_inc_s = self.torque_actual_permille = 0
        self._sync_count = 0
        self._pending_rpdo: dict[int, bytes] = {}
        self._next_heartbeat_ns: int | None = None

    # ------------------------------------------------------------------ the caller's side
    def power_on(self, now_ns: int) -> list[tuple[int, bytes]]:
        """Initialisation done: boot-up message, pre-operational, switch on disabled."""
        self.state = sm.after_power_on()
        return self._boot(now_ns)

    def set_measurements(self, position_inc: int, load_position_inc: int, velocity_inc_s: int,
                         torque_actual_permille: int) -> None:
        self.position_inc, self.load_position_inc = int(position_inc), int(load_position_inc)
        self.velocity_inc_s, self.torque_actual_permille = int(velocity_inc_s), int(torque_actual_permille)

    @property
    def applied_torque_nm(self) -> float:
        """The motor torque the drive applies: the target torque (per mille of the rated torque,
        0x6076 in mN·m) while operation is enabled in cyclic synchronous torque mode, else 0."""
        if self.state is not sm.S.OPERATION_ENABLED or self._value(0x6060) != CYCLIC_SYNCHRONOUS_TORQUE:
            return 0.0
        return self._value(0x6071) * self._value(0x6076) * 1e-6

    @property
    def statusword(self) -> int:
        return sm.statusword(self.state)

    def handle(self, can_id: int, data: bytes, now_ns: int) -> list[tuple[int, bytes]]:
        """Everything one received frame makes the drive send."""
        if can_id == 0x000:
            self._nmt(data, now_ns)
        elif can_id == self._value(0x1005) & 0x7FF:
            self._sync()
        elif can_id == 0x600 + self.node_id:
            self.node.sdo.on_request(can_id, data, now_ns * 1e-9)
        else:
            for k in self._pdo_numbers(0x1400):
                if self._cob_id(0x1400 + k) == can_id and self.nmt_state == NMT_OPERATIONAL:
                    if self._value(0x1400 + k, 2) <= 240:
                        self._pending_rpdo[k] = bytes(data)  # applied at the next SYNC
                    else:
                        self._apply_rpdo(k, bytes(data))
        return self._outbox.take()

    def periodic(self, now_ns: int) -> list[tuple[int, bytes]]:
        """The heartbeat when it is due (0x1017 ms; 0: none)."""
        period_ms = self._value(0x1017)
        if period_ms and self.nmt_state != NMT_INITIALISING:
            if self._next_heartbeat_ns is None or now_ns >= self._next_heartbeat_ns:
                self._next_heartbeat_ns = now_ns + period_ms * 1_000_000
                return [(0x700 + self.node_id, bytes((self.nmt_state,)))]
        return []

    # ---------------------------------------------------------------------- protocol
    def _boot(self, now_ns: int) -> list[tuple[int, bytes]]:
        self.nmt_state = NMT_PRE_OPERATIONAL
        self._sync_count = 0
        self._pending_rpdo.clear()
        self._next_heartbeat_ns = None
        return [(0x700 + self.node_id, b"\x00")]

    def _nmt(self, data: bytes, now_ns: int) -> None:
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        if command == 0x01:
            self.nmt_state = NMT_OPERATIONAL
        elif command == 0x02:
            self.nmt_state = NMT_STOPPED
        elif command == 0x80:
            self.nmt_state = NMT_PRE_OPERATIONAL
        elif command in (0x81, 0x82):
            if command == 0x81:  # reset node: the application too
                self.node.data_store.clear()
                self.state = sm.after_power_on()
            self._outbox.frames.extend(self._boot(now_ns))

    def _sync(self) -> None:
        if self.nmt_state != NMT_OPERATIONAL:
            return
        for k, data in sorted(self._pending_rpdo.items()):
            self._apply_rpdo(k, data)
        self._pending_rpdo.clear()
        self._sync_count += 1
        for k in self._pdo_numbers(0x1800):
            kind = self._value(0x1800 + k, 2)
            if 1 <= kind <= 240 and self._sync_count % kind == 0:
                self._outbox.send_message(self._cob_id(0x1800 + k), self._pack(0x1A00 + k))

    def _apply_rpdo(self, k: int, data: bytes) -> None:
        offset = 0
        for index, sub, bits in self._mapping(0x1600 + k):
            size = bits // 8
            self.node.set_data(index, sub, data[offset:offset + size])
            offset += size

    def _pack(self, mapping_index: int) -> bytes:
        return b"".join(self.node.get_data(index, sub) for index, sub, _ in self._mapping(mapping_index))

    def _mapping(self, mapping_index: int) -> list[tuple[int, int, int]]:
        entries = []
        for i in range(1, self._value(mapping_index, 0) + 1):
            word = self._value(mapping_index, i)
            entries.append((word >> 16, (word >> 8) & 0xFF, word & 0xFF))
        return entries

    def _pdo_numbers(self, base: int) -> list[int]:
        """The PDOs of a kind (0x1400: RPDOs, 0x1800: TPDOs) the dictionary has and that are valid."""
        return [k for k in range(4) if base + k in self.node.object_dictionary and self._cob_id(base + k) is not None]

    def _cob_id(self, comm_index: int) -> int | None:
        word = self._value(comm_index, 1)
        return None if word & 0x8000_0000 else word & 0x7FF

    def _value(self, index: int, sub: int = 0):
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        return obj.decode_raw(self.node.get_data(index, sub))

    # ------------------------------------------------------- the object dictionary's live values
    def _read(self, index: int, subindex: int, od):
        if (index, subindex) not in _LIVE:
            return None
        return {0x6041: self.statusword, 0x6061: self._value(0x6060), 0x6064: self.position_inc,
                0x606C: self.velocity_inc_s, 0x6077: self.torque_actual_permille, 0x60E4: self.load_position_inc,
                0x603F: self.error_code, 0x1001: 1 if self.error_code else 0}[index]

    def _written(self, index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6040:
            controlword = od.decode_raw(data)
            self.state = sm.next_state(self.state, controlword, self.controlword)
            self.controlword = controlword
        elif (index, subindex) in _LIVE:
            raise SdoAbortedError(0x06010002)  # attempt to write a read-only object
