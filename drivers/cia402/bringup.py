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

from dataclasses import dataclass

from mrm_hil.drivers.canopen_node.bringup import NMT_PRE_OPERATIONAL, NMT_START, Bringup, Step, pdo_steps

DEVICE_PROFILE_402 = 0x0192
CYCLIC_SYNCHRONOUS_TORQUE = 10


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
        *pdo_steps(0x1400, 0x1600, 0x200 + n, 1, [0x60400010, 0x60710010], "RPDO1"),
        *pdo_steps(0x1800, 0x1A00, 0x180 + n, 1, [0x60640020, 0x60E40120], "TPDO1"),
        *pdo_steps(0x1801, 0x1A01, 0x280 + n, config.status_every_syncs, [0x60410010, 0x60770010, 0x606C0020], "TPDO2"),
        Step("NMT operational", nmt=NMT_START),
    ]


__all__ = ["Bringup", "BringupConfig", "Step", "cst_steps"]
