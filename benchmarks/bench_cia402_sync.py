"""What one control cycle of two emulated CiA 402 drives costs on the emulator's side, by the two
ways a SYNC can be served (median of 5 runs of 2000 cycles each, microseconds per cycle):

- "dictionary": the CANopen device's own SYNC (drivers/canopen_node/device.py handle): the pending
  RPDO applied and each TPDO packed from python canopen's object dictionary;
- "module": what the emulator runs (drivers/cia402/module.py): the RPDO applied, the TPDOs built
  by the module link from the module's own state (feedback_rows), none packed from the dictionary.

    python benchmarks/bench_cia402_sync.py
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from mrm_hil.config import load_profile
from mrm_hil.drivers.cia402.module import SYNC_ID, Cia402ModuleLink

CYCLES, RUNS = 2000, 5


def _operational_link() -> Cia402ModuleLink:
    link = Cia402ModuleLink(load_profile("mrm2-cia402"))
    for drive in link.drives:
        drive.handle(0x000, bytes((0x01, drive.node_id)), 0)  # NMT start
    return link


def _cycle_us(serve_sync) -> float:
    link = _operational_link()
    rows = np.array([[0, 1000, 2000, 1, 0, 0], [1, 1000, 2000, 1, 0, 0]], dtype=np.int64)
    rpdo = bytes((0x0F, 0x00, 0x0A, 0x00))
    t0 = time.perf_counter()
    for _ in range(CYCLES):
        for drive in link.drives:
            link.decode(0x200 + drive.node_id, rpdo)
        serve_sync(link, rows)
    return (time.perf_counter() - t0) / CYCLES * 1e6


def _dictionary(link, rows) -> None:
    for drive in link.drives:
        drive.handle(SYNC_ID, b"", 0)


def _module(link, rows) -> None:
    link.decode(SYNC_ID, b"")
    link.feedback_rows(rows, 2, 0)


def main() -> None:
    for name, serve in (("dictionary", _dictionary), ("module", _module)):
        print(f"{name:>10}: {statistics.median(_cycle_us(serve) for _ in range(RUNS)):7.1f} us per cycle (2 drives)")


if __name__ == "__main__":
    main()
