"""An emulated CiA 406 single-turn absolute rotary encoder as a CANopen device (drivers/canopen_node/:
dictionary from the EDS, SDO, NMT, TPDO1 on SYNC, heartbeat): its position value 0x6004 is the
count the caller measured (`set_count`), within the total measuring range 0x6002, counting the
other way when the operating parameters' code sequence bit (0x6000 bit 0) is set."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from canopen.sdo import SdoAbortedError

from mrm_hil.drivers.canopen_node import CanopenDevice

DEFAULT_EDS = Path(str(resources.files(__package__).joinpath("mrm-hil-encoder.eds")))
CODE_SEQUENCE_CCW = 0x0001


class EmulatedEncoder(CanopenDevice):
    def __init__(self, node_id: int, eds: str | Path = DEFAULT_EDS):
        self.count = 0  # in measuring units, clockwise (the caller's)
        self._code: tuple[int, bool] | None = None  # (0x6002, code sequence ccw), read again after a write
        super().__init__(node_id, eds)
        self.tpdo1_id = 0x180 + node_id  # where its position goes: the EDS's COB-ID, the one a host sets

    def set_count(self, count: int) -> None:
        self.count = int(count)

    @property
    def position_value(self) -> int:
        """0x6004: the count within the total measuring range, in the configured code sequence."""
        if self._code is None:  # (the dictionary's values: ~10 us a read, once a cycle is too much)
            self._code = (self.value(0x6002), bool(self.value(0x6000) & CODE_SEQUENCE_CCW))
        span, ccw = self._code
        return (-self.count if ccw else self.count) % span

    def _live(self, index: int, subindex: int):
        return self.position_value if index == 0x6004 else None

    def _reset_application(self) -> None:
        self._code = None

    def _on_write(self, index: int, subindex: int, value) -> None:
        if index in (0x6000, 0x6002):
            self._code = None
        if index == 0x6004:
            raise SdoAbortedError(0x06010002)  # read only
        if index in (0x6001, 0x6002) and value == 0:
            raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
