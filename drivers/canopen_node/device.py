"""An emulated CANopen (CiA 301) device: frames in, frames out, no I/O of its own (the emulator or
a test carries them).

python canopen's LocalNode holds the object dictionary (from the device's EDS) and answers SDO
requests. What a LocalNode leaves to its application is done here: NMT (boot-up, pre-operational,
operational, stopped, the resets), RPDOs applied at the next SYNC (transmission types 0..240) or on
arrival (254, 255), TPDOs on SYNC (type n: every n-th) only while operational, and the heartbeat
at the producer heartbeat time 0x1017, on the time the caller gives (lock-step stays
deterministic). A device profile (a CiA 402 drive, a CiA 406 encoder) adds its objects' live values
(`_live`) and what a write to an object does (`_on_write`).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import canopen
from canopen.objectdictionary import datatypes

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
_PDO_PARAMETERS = frozenset(range(0x1400, 0x1C00)) | {0x1005}  # a write to one: the PDO cache is read again
OutFrame = tuple[int, bytes]


class Outbox:
    """The network a LocalNode sends through: it keeps the frames for the caller to send."""

    def __init__(self):
        self.frames: list[OutFrame] = []

    def send_message(self, can_id, data, remote=False) -> None:
        self.frames.append((int(can_id), bytes(data)))

    def send_periodic(self, can_id, data, period, remote=False):
        return _NoTask()  # the device sends its heartbeat itself, on the caller's time

    def subscribe(self, can_id, callback) -> None:
        pass

    def unsubscribe(self, can_id, callback=None) -> None:
        pass

    def take(self) -> list[OutFrame]:
        frames, self.frames = self.frames, []
        return frames


class _NoTask:
    def stop(self) -> None:
        pass

    def update(self, data) -> None:
        pass


class _PdoParameters(NamedTuple):
    rpdos: list[tuple[int, int, int, list[tuple[int, int, int]]]]  # (number, COB-ID, transmission type, mapping)
    tpdos: list[tuple[int, int, int, list[tuple[int, int, int]]]]
    rpdo_mapping: dict[int, list[tuple[int, int, int]]]  # number -> (index, sub-index, bits) of each object
    objects: dict[tuple[int, int], tuple[object, bool | None]]  # an RPDO's object -> (variable, signed; None: no integer)
    sync_cob_id: int


class CanopenDevice:
    def __init__(self, node_id: int, eds: str | Path):
        self.node_id = node_id
        self.node = canopen.LocalNode(node_id, str(eds))
        self._outbox = Outbox()
        self.node.associate_network(self._outbox)
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._written)
        self.nmt_state = NMT_INITIALISING
        self._sync_count = 0
        self._pending_rpdo: dict[int, bytes] = {}
        self._next_heartbeat_ns: int | None = None
        # the PDOs' communication and mapping parameters and the SYNC's COB-ID, read from the
        # dictionary once and again after a write to them (0x1005, 0x1400-0x1BFF) or a reset
        # (_pdo_parameters): reading them on every frame cost ~150 us a SYNC per drive, most of
        # a 1 kHz cycle for two
        self._pdo_cache: _PdoParameters | None = None

    # ------------------------------------------------------------------ the caller's side
    def power_on(self, now_ns: int) -> list[OutFrame]:
        """Initialisation done: the boot-up message, pre-operational."""
        self._reset_application()
        return self._boot()

    def handle(self, can_id: int, data: bytes, now_ns: int) -> list[OutFrame]:
        """Everything one received frame makes the device send."""
        if can_id == 0x000:
            self._nmt(bytes(data))
        elif can_id == self._pdo_parameters().sync_cob_id:
            self._sync()
        elif can_id == 0x600 + self.node_id:
            self.node.sdo.on_request(can_id, data, now_ns * 1e-9)
        elif self.nmt_state == NMT_OPERATIONAL:
            for k, cob_id, transmission, _ in self._pdo_parameters().rpdos:
                if cob_id == can_id:
                    if transmission <= 240:
                        self._pending_rpdo[k] = bytes(data)  # applied at the next SYNC
                    else:
                        self._apply_rpdo(k, bytes(data))
        return self._outbox.take()

    def apply_sync(self) -> None:
        """A SYNC for a caller that sends the TPDOs itself, from its own state (the emulator's
        modules): the pending RPDOs act, the SYNC is counted, no TPDO is packed."""
        self._sync(pack=False)

    def periodic(self, now_ns: int) -> list[OutFrame]:
        """The heartbeat when it is due (0x1017 ms; 0: none)."""
        period_ms = self.value(0x1017)
        if period_ms and self.nmt_state != NMT_INITIALISING:
            if self._next_heartbeat_ns is None or now_ns >= self._next_heartbeat_ns:
                self._next_heartbeat_ns = now_ns + period_ms * 1_000_000
                return [(0x700 + self.node_id, bytes((self.nmt_state,)))]
        return []

    def value(self, index: int, sub: int = 0):
        """An object's value as the device's dictionary holds it now."""
        return self._variable(index, sub).decode_raw(self.node.get_data(index, sub))

    def _variable(self, index: int, sub: int):
        obj = self.node.object_dictionary[index]
        return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]

    # ------------------------------------------------------------ for a device profile
    def _live(self, index: int, subindex: int):
        """The live value of an object the device measures (None: what the dictionary holds)."""
        return None

    def _on_write(self, index: int, subindex: int, value) -> None:
        """A write to an object (by SDO or an RPDO) is about to be stored."""

    def _reset_application(self) -> None:
        """Power-on or an NMT reset node: the device's own state back to its start."""

    # ---------------------------------------------------------------------- CiA 301
    def _boot(self) -> list[OutFrame]:
        self.nmt_state = NMT_PRE_OPERATIONAL
        self._sync_count = 0
        self._pending_rpdo.clear()
        self._next_heartbeat_ns = None
        return [(0x700 + self.node_id, b"\x00")]

    def _nmt(self, data: bytes) -> None:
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
            if command == 0x81:  # reset node: the application's parameters and state too
                self.node.data_store.clear()
                self._pdo_cache = None
                self._reset_application()
            self._outbox.frames.extend(self._boot())

    def _sync(self, pack: bool = True) -> None:
        if self.nmt_state != NMT_OPERATIONAL:
            return
        for k, data in sorted(self._pending_rpdo.items()):
            self._apply_rpdo(k, data)
        self._pending_rpdo.clear()
        self._sync_count += 1
        if not pack:
            return
        for _, cob_id, kind, mapping in self._pdo_parameters().tpdos:
            if 1 <= kind <= 240 and self._sync_count % kind == 0:
                self._outbox.send_message(cob_id, b"".join(self.node.get_data(index, sub) for index, sub, _ in mapping))

    def _apply_rpdo(self, k: int, data: bytes) -> None:
        # what LocalNode.set_data does (the write callback, then the store), with each mapped
        # object looked up once (_pdo_parameters): set_data finds it again on every write, ~20 us each
        parameters = self._pdo_parameters()
        store = self.node.data_store
        offset = 0
        for index, sub, bits in parameters.rpdo_mapping[k]:
            size = bits // 8
            raw = data[offset:offset + size]
            obj, signed = parameters.objects[(index, sub)]
            # an integer as int.from_bytes reads it (canopen's decode_raw is a struct lookup each call)
            self._stored(index, sub, obj.decode_raw(raw) if signed is None else int.from_bytes(raw, "little", signed=signed))
            store.setdefault(index, {})[sub] = raw
            offset += size

    def _pdo_parameters(self) -> _PdoParameters:
        if self._pdo_cache is None:
            rpdos, tpdos = ([(k, self._cob_id(kind + k), self.value(kind + k, 2), self._mapping(kind + 0x200 + k))
                             for k in self._pdo_numbers(kind)] for kind in (0x1400, 0x1800))
            objects = {}
            for _, _, _, mapping in rpdos:
                for index, sub, _ in mapping:
                    obj = self._variable(index, sub)
                    objects[(index, sub)] = (obj, True if obj.data_type in datatypes.SIGNED_TYPES else False
                                             if obj.data_type in datatypes.UNSIGNED_TYPES else None)
            self._pdo_cache = _PdoParameters(rpdos, tpdos, {k: m for k, _, _, m in rpdos}, objects,
                                             self.value(0x1005) & 0x7FF)
        return self._pdo_cache

    def _mapping(self, mapping_index: int) -> list[tuple[int, int, int]]:
        """(index, sub-index, bits) of each object a PDO maps."""
        entries = []
        for i in range(1, self.value(mapping_index, 0) + 1):
            word = self.value(mapping_index, i)
            entries.append((word >> 16, (word >> 8) & 0xFF, word & 0xFF))
        return entries

    def _pdo_numbers(self, base: int) -> list[int]:
        """The PDOs of a kind (0x1400: RPDOs, 0x1800: TPDOs) the dictionary has and that are valid."""
        return [k for k in range(4) if base + k in self.node.object_dictionary and self._cob_id(base + k) is not None]

    def _cob_id(self, comm_index: int) -> int | None:
        word = self.value(comm_index, 1)
        return None if word & 0x8000_0000 else word & 0x7FF

    def _read(self, index: int, subindex: int, od):
        return self._live(index, subindex)

    def _written(self, index: int, subindex: int, od, data: bytes) -> None:
        self._stored(index, subindex, od.decode_raw(data))

    def _stored(self, index: int, subindex: int, value) -> None:
        """A write (by SDO or an RPDO) about to be stored: the device profile's reaction, and the
        PDO parameters read again when next needed if it changes one."""
        if index in _PDO_PARAMETERS:
            self._pdo_cache = None
        self._on_write(index, subindex, value)
