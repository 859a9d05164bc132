"""Bringing a CiA 402 drive up for cyclic synchronous torque, step by step without blocking: NMT
pre-operational, the device type checked, the mode of operation, the rated torque read, the
position encoder resolution checked against the profile's motor encoder (0x608F), the
heartbeats (the drive's producer, its consumer of the host's), the SYNC period, the PDO mappings,
NMT operational. Each SDO step sends its request and waits for the answer in a later cycle; the
caller decides how long to wait (its phase's budget) and ends the bring-up when it stops.

    steps = cst_steps(node_id, BringupConfig(...))
    bringup = Bringup(node_id, steps)
    each cycle: send bringup.frames(); hand it every received frame (bringup.absorb); until
    bringup.done (values: what was read, e.g. the rated torque) or bringup.failure (one line).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from . import sdo

DEVICE_PROFILE_402 = 0x0192
NMT_START, NMT_PRE_OPERATIONAL = 0x01, 0x80
CYCLIC_SYNCHRONOUS_TORQUE = 10
_INVALID = 0x8000_0000


@dataclass(frozen=True)
class Step:
    """One step: an NMT command (nmt set), or an SDO download (value set) or upload of index:sub;
    an upload's `check` says what is wrong with the value read, given the values kept before it
    (None: nothing), `keep` names it."""

    what: str
    index: int = 0
    sub: int = 0
    value: int | None = None
    size: int = 4
    nmt: int | None = None
    check: object = None  # Callable[[int, dict[str, int]], str | None]: the value, those kept before it
    keep: str | None = None


@dataclass(frozen=True)
class BringupConfig:
    rate_hz: float = 1000.0
    host_node: int = 0x7F
    heartbeat_ms: int = 100  # the drive's producer heartbeat
    host_heartbeat_timeout_ms: int = 300  # the drive's consumer: the host's heartbeat at most this old
    status_every_syncs: int = 1  # TPDO2 (statusword, torque, velocity) on every n-th SYNC
    # the profile's motor encoder: 0x6064 must count this many increments a motor revolution
    # (0x608F); None: not checked
    motor_counts_per_rev: int | None = None


def _device_type_check(value: int, _read: dict) -> str | None:
    if value & 0xFFFF != DEVICE_PROFILE_402:
        return f"device type 0x{value:08X} is not a CiA 402 drive (profile 0x{DEVICE_PROFILE_402:04X})"
    return None


def _rated_torque_check(value: int, _read: dict) -> str | None:
    return "motor rated torque 0x6076 is 0 mN·m" if value == 0 else None


def _resolution_check(counts_per_rev: int):
    def check(revolutions: int, read: dict) -> str | None:
        increments = read["encoder_increments"]
        if revolutions == 0 or increments != counts_per_rev * revolutions:
            return (f"position encoder resolution 0x608F is {increments} increments per {revolutions} motor "
                    f"revolution(s); the profile's motor_encoder_counts_per_rev is {counts_per_rev}: the torsion, "
                    "so the torque estimate, would be wrong by their ratio")
        return None

    return check


def _pdo(comm: int, mapping: int, cob_id: int, transmission: int, objects: list[int], name: str) -> list[Step]:
    """Remap a PDO as CiA 301 says: invalidate it, clear its mapping, map, count, set its
    transmission type, validate it."""
    steps = [Step(f"{name}: invalidate", comm, 1, cob_id | _INVALID), Step(f"{name}: clear", mapping, 0, 0, size=1)]
    steps += [Step(f"{name}: map 0x{word:08X}", mapping, k + 1, word) for k, word in enumerate(objects)]
    return steps + [Step(f"{name}: {len(objects)} objects", mapping, 0, len(objects), size=1),
                    Step(f"{name}: transmission type {transmission}", comm, 2, transmission, size=1),
                    Step(f"{name}: valid", comm, 1, cob_id)]


def cst_steps(node_id: int, config: BringupConfig = BringupConfig()) -> list[Step]:
    """The bring-up of one drive for cyclic synchronous torque with mrm-hil's PDOs: RPDO1
    controlword + target torque (acting at the next SYNC), TPDO1 position + load-side position
    (every SYNC), TPDO2 statusword + torque actual + velocity (every status_every_syncs-th)."""
    n = node_id
    return [
        Step("NMT pre-operational", nmt=NMT_PRE_OPERATIONAL),
        Step("device type", 0x1000, 0, check=_device_type_check),
        Step("mode of operation: cyclic synchronous torque", 0x6060, 0, CYCLIC_SYNCHRONOUS_TORQUE, size=1),
        Step("motor rated torque", 0x6076, 0, check=_rated_torque_check, keep="rated_torque_mnm"),
        *([Step("position encoder resolution: increments", 0x608F, 1, keep="encoder_increments"),
           Step("position encoder resolution: motor revolutions", 0x608F, 2,
                check=_resolution_check(config.motor_counts_per_rev))] if config.motor_counts_per_rev else []),
        Step("producer heartbeat", 0x1017, 0, config.heartbeat_ms, size=2),
        Step("consumer heartbeat of the host", 0x1016, 1, config.host_node << 16 | config.host_heartbeat_timeout_ms),
        Step("communication cycle period", 0x1006, 0, round(1e6 / config.rate_hz)),
        *_pdo(0x1400, 0x1600, 0x200 + n, 1, [0x60400010, 0x60710010], "RPDO1"),
        *_pdo(0x1800, 0x1A00, 0x180 + n, 1, [0x60640020, 0x60E40120], "TPDO1"),
        *_pdo(0x1801, 0x1A01, 0x280 + n, config.status_every_syncs, [0x60410010, 0x60770010, 0x606C0020], "TPDO2"),
        Step("NMT operational", nmt=NMT_START),
    ]


@dataclass
class Bringup:
    node_id: int
    steps: list[Step]
    position: int = 0
    waiting: bool = False
    failure: str | None = None
    values: dict[str, int] = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.position >= len(self.steps) and self.failure is None

    @property
    def step(self) -> Step | None:
        return self.steps[self.position] if self.position < len(self.steps) else None

    def frames(self) -> list[tuple[int, bytes]]:
        """The frames to send now: NMT steps at once (a drive does not answer them), up to the
        next SDO request, which is then awaited."""
        out = []
        while not self.waiting and self.failure is None and (step := self.step) is not None:
            if step.nmt is not None:
                out.append((0x000, bytes((step.nmt, self.node_id))))
                self.position += 1
                continue
            if step.value is None:
                request = sdo.upload_request(step.index, step.sub)
            else:
                request = sdo.download_request(step.index, step.sub, (step.value & (1 << 8 * step.size) - 1)
                                               .to_bytes(step.size, "little"))
            out.append((sdo.REQUEST_BASE + self.node_id, request))
            self.waiting = True
        return out

    def absorb(self, can_id: int, data: bytes) -> None:
        """A received frame: the awaited answer moves the bring-up on (or ends it, failed)."""
        step = self.step
        if can_id != sdo.RESPONSE_BASE + self.node_id or not self.waiting or step is None:
            return
        response = sdo.parse_response(bytes(data))
        if response is None or (response.index, response.sub) != (step.index, step.sub):
            return
        self.waiting = False
        where = f"node {self.node_id}: {step.what} (0x{step.index:04X}:{step.sub:02X})"
        if response.kind == "abort":
            self.failure = f"{where}: {sdo.abort_text(response.code)}"
        elif (response.kind == "upload") != (step.value is None):
            self.failure = f"{where}: the drive answered a {response.kind} to a {'download' if step.value is not None else 'upload'}"
        else:
            if response.kind == "upload":
                value = int.from_bytes(response.data, "little")
                problem = step.check(value, self.values) if step.check is not None else None
                if problem is not None:
                    self.failure = f"{where}: {problem}"
                    return
                if step.keep is not None:
                    self.values[step.keep] = value
            self.position += 1
