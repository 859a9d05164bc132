"""The emulated drives' side of CiA 402 (mrm_hil.protocol.ModuleLink): each joint module of the
emulator behind a CANopen drive of its own (drive.py: its object dictionary, SDO, NMT, the CiA 402
state machine).

The emulator's rules for a module (emulator/arm.py: enable only when homed and with a live host,
the command timeout, the brake's delays, its faults) stay the emulator's; this link translates:

- the drive's SDO and NMT answers go out as they are (Reply); NMT start also homes the module (the
  host homes CiA 402 drives itself, by an offset: bringup.py, host.py);
- an RPDO (controlword, target torque) is the joint's torque command (Setpoints; its counter the
  SYNCs seen, so a doubled RPDO is one); the host sends its RPDOs before the SYNC, at which the
  drive applies them, and the state changes the controlword makes there become the module's
  requests (operation enabled: ENABLE; leaving it: DISABLE; leaving fault: FAULT_RESET); a module
  that refuses puts the drive back where it was;
- a write of 0x60FE:01 (the brake) is BRAKE_ENGAGE or BRAKE_RELEASE, the SDO's answer the module's;
- a module's answer to a command is TPDO1 (position: its motor count, load-side position: its
  link count) and TPDO2 (statusword from the drive's state and the module's brake, torque, speed);
  its state report is the drive's heartbeat, and a module's fault the drive's EMCY and fault state;
- the force sensor is a CANopen node answering with a TPDO (fx, fy in 0.01 N) once NMT started.
"""

from __future__ import annotations

import zlib

from mrm_hil.drivers.canopen_node.force_sensor import SensorNmt, encode_force
from mrm_hil.protocol.host import OutFrame
from mrm_hil.protocol.module import DriveRequest, HostAlive, ModuleLink, Reply, Setpoints
from mrm_hil.protocol.types import DriveFlag, DriveState, Request, RequestResult

from mrm_hil.drivers.canopen_node import sdo
from .emcy import emcy_code
from . import statemachine as sm
from .drive import SET_BRAKE, SW_BRAKE_SET, EmulatedDrive
from .options import drive_eds
from .schedule import HOST_NODE

SYNC_ID = 0x080
OPERATIONAL = 0x05  # NMT
_S = sm.State402
_SYNTHETIC = -1  # the ticket of a request the link makes (no frame answers it)


class Cia402ModuleLink(ModuleLink):
    command_counter_modulus = 16
    status_counter_modulus = 256
    protocol_version = 1

    def __init__(self, profile):
        super().__init__(profile)
        self._nodes = [j.node_id for j in profile.joints]
        self._joint_of = {node: i for i, node in enumerate(self._nodes)}
        eds = drive_eds(profile)  # (the profile's, checked when it was loaded)
        self.drives = [EmulatedDrive(node, eds) for node in self._nodes]
        for drive, joint in zip(self.drives, profile.joints):  # the module's motor encoder (0x608F: per 1 revolution)
            drive.node.set_data(0x608F, 1, joint.motor_encoder_counts_per_rev.to_bytes(4, "little"))
        for drive in self.drives:
            drive.power_on(0)
        fs = profile.force_sensor
        self._sensor_node = fs.node_id
        self._sensor_nmt = SensorNmt(fs.node_id)
        self._syncs = 0
        self._pending: dict[int, bytes] = {}  # joint -> its RPDO since the last SYNC
        self._brake_answers: dict[int, tuple[OutFrame, ...]] = {}  # joint -> the SDO answer, until the module decides
        self._before: dict[int, sm.State402] = {}  # joint -> the drive's state before a change the module may refuse

    @property
    def receive_ids(self) -> list[int]:
        return [0x000, SYNC_ID, 0x700 + HOST_NODE] + [base + n for n in self._nodes for base in (0x200, sdo.REQUEST_BASE)]

    heartbeat_ids = frozenset((0x700 + HOST_NODE,))

    @property
    def command_ids(self) -> frozenset[int]:
        return frozenset(0x200 + n for n in self._nodes)

    def setpoints_into(self, arbitration_id, data, torque_nm, enable, addressed):
        # the torque commands act at the SYNC, which also changes the drives' states (requests
        # the emulator must see first): every frame goes through decode
        return None

    def decode(self, arbitration_id: int, data: bytes):
        data = bytes(data)
        if arbitration_id == 0x000:
            return self._nmt(data)
        if arbitration_id == SYNC_ID:
            return self._sync()
        if arbitration_id == 0x700 + HOST_NODE:
            return HostAlive(None)  # a CANopen heartbeat carries the host's NMT state, no counter
        base, i = arbitration_id & 0x780, self._joint_of.get(arbitration_id & 0x7F)
        if i is None:
            return None
        drive = self.drives[i]
        if base == sdo.REQUEST_BASE:
            frames = tuple(drive.handle(arbitration_id, data, 0))
            if len(data) == 8 and data[0] & 0xE0 == 0x20 and (data[1] | data[2] << 8, data[3]) == (0x60FE, 1):
                self._brake_answers[i] = frames
                brake = int.from_bytes(data[4:8], "little") & SET_BRAKE
                return DriveRequest(i, int(Request.BRAKE_ENGAGE if brake else Request.BRAKE_RELEASE), 0, _SYNTHETIC)
            return Reply(i, frames)
        if base == 0x200 and len(data) == 4:
            if drive.nmt_state != OPERATIONAL:
                # PDOs only in NMT operational: the drive neither takes the torque nor answers
                # the SYNC (an enabled module then stops for want of commands)
                return None
            drive.handle(arbitration_id, data, 0)  # pending: the drive applies it at the SYNC that follows
            self._pending[i] = data
            return []  # nothing acts before the SYNC
        return None

    def _nmt(self, data: bytes) -> list:
        self._sensor_nmt.command(data)
        inputs = []
        for i, drive in enumerate(self.drives):
            was = drive.nmt_state
            frames = drive.handle(0x000, data, 0)
            if frames:
                inputs.append(Reply(i, tuple(frames)))
            if was != 0x05 and drive.nmt_state == 0x05:
                # operational after the host's bring-up: the module counts as homed (the host
                # homes a CiA 402 drive by an offset of its own)
                inputs.append(DriveRequest(i, int(Request.SET_HOME), 0, _SYNTHETIC))
        return inputs

    def _sync(self) -> list:
        """The SYNC: each drive applies its pending RPDO (the state changes it makes are the
        modules' requests), then the modules that got one take their torque and answer, all
        at once (one answer of each, one of the force sensor)."""
        self._syncs += 1
        inputs: list = []
        for i, drive in enumerate(self.drives):
            before = drive.state
            drive.apply_sync()  # the pending RPDO acts; the TPDOs are the module's (feedback_rows)
            after = drive.state
            request = None
            if after is _S.OPERATION_ENABLED and before is not _S.OPERATION_ENABLED:
                request = Request.ENABLE
            elif before is _S.OPERATION_ENABLED and after is not _S.OPERATION_ENABLED:
                request = Request.DISABLE
            elif before is _S.FAULT and after is not _S.FAULT:
                request = Request.FAULT_RESET
            if request is not None:
                self._before[i] = before
                inputs.append(DriveRequest(i, int(request), 0, _SYNTHETIC))
        if self._pending:
            rpdos = sorted(self._pending.items())
            self._pending.clear()
            torques = {}
            for i, data in rpdos:
                controlword = int.from_bytes(data[:2], "little")
                per_mille = int.from_bytes(data[2:4], "little", signed=True)
                torques[i] = (per_mille * self.drives[i].rated_torque_mnm * 1e-6, controlword & 0x0F == sm.CW_ENABLE_OPERATION)
            # the key: what an exact repetition repeats (the same RPDOs again)
            key = zlib.crc32(b"".join(bytes((i,)) + data for i, data in rpdos))
            inputs.append(Setpoints(self._syncs % self.command_counter_modulus, key, torques))
        return inputs

    def answer(self, joint: int, request: int, result: int, value: int, ticket: int) -> OutFrame | None:
        drive = self.drives[joint]
        if request in (Request.BRAKE_ENGAGE, Request.BRAKE_RELEASE):
            frames = self._brake_answers.pop(joint, ())
            if result == RequestResult.OK and frames:
                return frames[0]
            return (sdo.RESPONSE_BASE + drive.node_id, bytes((0x80, 0xFE, 0x60, 0x01)) + (0x08000022).to_bytes(4, "little"))
        if result != RequestResult.OK and joint in self._before:
            drive.state = self._before.pop(joint)  # the module refused: the drive stays where it was
        else:
            self._before.pop(joint, None)
        return None

    def feedback(self, joint: int, motor_count: int, link_count: int, flags: int, counter: int) -> OutFrame:
        raise NotImplementedError("CiA 402 answers a command with two TPDOs: feedback_rows")

    def feedback_rows(self, rows, count: int, counter: int) -> list[OutFrame]:
        out = []
        for joint, motor, link, flags in rows[:count, :4].tolist():
            drive, node = self.drives[joint], self._nodes[joint]
            # a module's fault reaches the drive with its code through status_rows (its EMCY)
            word = sm.statusword(drive.state) | (SW_BRAKE_SET if flags & DriveFlag.BRAKE_ENGAGED else 0)
            out.append((0x180 + node, (motor & 0xFFFF_FFFF).to_bytes(4, "little") + (link & 0xFFFF_FFFF).to_bytes(4, "little")))
            out.append((0x280 + node, word.to_bytes(2, "little") + bytes(6)))
        return out

    def status(self, joint: int, state: int, fault_code: int, flags: int, uptime_ms: int, counter: int) -> OutFrame:
        return 0x700 + self._nodes[joint], bytes((self.drives[joint].nmt_state,))

    def status_rows(self, rows, count: int) -> list[OutFrame]:
        out = []
        for joint, state, fault_code, flags, uptime_ms, counter in rows[:count].tolist():
            drive = self.drives[joint]
            if state == DriveState.FAULT and drive.state is not _S.FAULT:
                out += drive.fault(emcy_code(fault_code))
            out.append(self.status(joint, state, fault_code, flags, uptime_ms, counter))
        return out

    def force(self, fx_n: float, fy_n: float, counter: int) -> OutFrame:
        if not self._sensor_nmt.operational:
            return None  # a CANopen node sends no PDO before the host starts it
        return 0x180 + self._sensor_node, encode_force(fx_n, fy_n)
