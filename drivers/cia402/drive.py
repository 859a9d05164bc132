"""An emulated CiA 402 servo drive with a load-side encoder, as a CANopen device on the bus
(drivers/canopen_node/device.py: the dictionary from the EDS, SDO, NMT, PDOs, heartbeat).

What it adds: the CiA 402 state machine on the controlword (statemachine.py), the measured values
(0x6064 position, 0x606C velocity, 0x60E4:01 load-side position, 0x6077 torque) from the caller
(`set_measurements`), the torque it applies (`applied_torque_nm`): the target torque, only in
operation enabled and cyclic synchronous torque mode, its holding brake, and its faults. The
brake is set by 0x60FE:01 bit 0 (digital outputs, "set brake") and always while the drive is not
in operation enabled; statusword bit 14 (manufacturer-specific; a real drive's manual says where
it reports its brake) says it is set. A fault (`fault(code)`) sends an EMCY with its error code and
puts the drive in fault (through fault reaction active) until a fault reset's rising edge.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from canopen.sdo import SdoAbortedError

from mrm_hil.drivers.canopen_node import CanopenDevice

from . import statemachine as sm

DEFAULT_EDS = Path(str(resources.files(__package__).joinpath("mrm-hil-drive.eds")))
CYCLIC_SYNCHRONOUS_TORQUE = 10
_MEASURED = {(0x6041, 0), (0x6061, 0), (0x6064, 0), (0x606C, 0), (0x6077, 0), (0x60E4, 1), (0x603F, 0), (0x1001, 0)}
SW_BRAKE_SET = 1 << 14  # manufacturer-specific statusword bit: the holding brake is set
SET_BRAKE = 0x0001  # 0x60FE:01 bit 0
EMCY_BASE = 0x080


class EmulatedDrive(CanopenDevice):
    def __init__(self, node_id: int, eds: str | Path = DEFAULT_EDS):
        self.state = sm.S.NOT_READY_TO_SWITCH_ON
        self.controlword = self.error_code = 0
        # what the drive measures (set_measurements): increments, increments/s, per mille
        self.position_inc = self.load_position_inc = self.velocity_inc_s = self.torque_actual_permille = 0
        super().__init__(node_id, eds)
        self.rated_torque_mnm = self.value(0x6076)  # kept with 0x6076 (_on_write): the cyclic path reads it

    def set_measurements(self, position_inc: int, load_position_inc: int, velocity_inc_s: int,
                         torque_actual_permille: int) -> None:
        self.position_inc, self.load_position_inc = int(position_inc), int(load_position_inc)
        self.velocity_inc_s, self.torque_actual_permille = int(velocity_inc_s), int(torque_actual_permille)

    @property
    def applied_torque_nm(self) -> float:
        """The motor torque the drive applies: the target torque (per mille of the rated torque,
        0x6076 in mN·m) while operation is enabled in cyclic synchronous torque mode, else 0."""
        if self.state is not sm.S.OPERATION_ENABLED or self.value(0x6060) != CYCLIC_SYNCHRONOUS_TORQUE:
            return 0.0
        return self.value(0x6071) * self.value(0x6076) * 1e-6

    @property
    def brake_set(self) -> bool:
        return self.state is not sm.S.OPERATION_ENABLED or bool(self.value(0x60FE, 1) & SET_BRAKE)

    @property
    def statusword(self) -> int:
        return sm.statusword(self.state) | (SW_BRAKE_SET if self.brake_set else 0)

    def fault(self, error_code: int) -> list[tuple[int, bytes]]:
        """The drive detects a fault: EMCY (error code, error register, 5 bytes 0), fault state."""
        self.error_code = error_code
        self.state = sm.S.FAULT  # through fault reaction active: this drive's reaction is immediate
        return [(EMCY_BASE + self.node_id, error_code.to_bytes(2, "little") + bytes((1,)) + bytes(5))]

    def _reset_application(self) -> None:
        self.state = sm.after_power_on()  # initialised: switch on disabled
        self.controlword = 0
        self.rated_torque_mnm = self.value(0x6076)  # power-on, a reset node: the dictionary's value

    def _live(self, index: int, subindex: int):
        if (index, subindex) not in _MEASURED:
            return None
        return {0x6041: self.statusword, 0x6061: self.value(0x6060), 0x6064: self.position_inc,
                0x606C: self.velocity_inc_s, 0x6077: self.torque_actual_permille, 0x60E4: self.load_position_inc,
                0x603F: self.error_code, 0x1001: 1 if self.error_code else 0}[index]

    def _on_write(self, index: int, subindex: int, value) -> None:
        if index == 0x6040:
            before = self.state
            self.state = sm.next_state(self.state, value, self.controlword)
            self.controlword = value
            if before is sm.S.FAULT and self.state is not sm.S.FAULT:
                self.error_code = 0  # reset: the EMCY "error reset" follows
                self._outbox.send_message(EMCY_BASE + self.node_id, bytes(8))
        elif (index, subindex) in _MEASURED:
            raise SdoAbortedError(0x06010002)  # attempt to write a read-only object
        elif index == 0x6076:
            self.rated_torque_mnm = value
