"""Benchmark of the session log: control-thread cost, writer throughput, encoding, compression.

    python benchmarks/bench_log.py [--seconds 3] [--quick]

Every figure is measured in this run, next to its baseline:
  * write() cost in the control thread (LogWriter) against a bare list.append of the same
    tuples (the floor) and against InlineLogWriter.write (MCAP + protobuf in the loop), all paced
    at 1 kHz with a 2-joint /cycle of 32 fields, 5 /can frames and one /truth record a cycle;
  * the writer process's throughput (records/s: end to end, and per second of its busy time);
  * protobuf encoding per record and per topic;
  * compression (none / lz4 / zstd) and chunk size: file size, bytes per cycle, writer cost.
Medians, p90/p99 and max; the VM's stalls show in the tails, not the medians.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

from mrm_hil.log import Field, InlineLogWriter, LogWriter, session_record_types
from mrm_hil.log.mcap_file import _Encoder

MS = 1_000_000
EXTRA = tuple(Field(f"term{i}", "double", unit="N*m") for i in range(20))
TYPES = session_record_types(2, EXTRA, truth=True)


def synthetic_cycle(k: int, rng: random.Random) -> list[tuple[str, int, tuple]]:
    """One 1 kHz cycle of a 2-joint session with sensor-like values (quantized + noise)."""
    t = k * MS
    q = tuple(round(0.3 * math.sin(k / (400 + 100 * j)) / 1.5e-5) * 1.5e-5 for j in range(2))
    th = tuple(round(100 * qi / 3.8e-4) * 3.8e-4 for qi in q)
    cyc = (
        k, t, t - MS + rng.randrange(200_000), 1000 + rng.randrange(60_000), 70_000 + rng.randrange(30_000), 0, "RUNNING",
        q,
        tuple(rng.gauss(0, 0.01) for _ in range(2)),
        th,
        tuple(rng.gauss(0, 1e-4) for _ in range(2)),
        tuple(rng.gauss(0.5, 0.05) for _ in range(2)),
        (True, True),
    ) + tuple(rng.gauss(0, 1) for _ in range(20))
    out = [("/cycle", t, cyc)]
    for j in range(5):
        payload = bytes(rng.randrange(256) for _ in range(6)) + bytes((k & 0xFF, j))
        out.append(("/can", t + j * 135_000, (t + j * 135_000, 0x100 + j, False, 8, payload,
                                               "tx" if j < 2 else "rx", "virtual:0", False)))
    tru = (t, q, tuple(rng.gauss(0, 0.01) for _ in range(2)), th,
           tuple(rng.gauss(1, 0.1) for _ in range(2)), tuple(rng.gauss(0.5, 0.05) for _ in range(2)),
           (rng.gauss(0, 1), rng.gauss(0, 1)), (0.35 + q[0] * 0.1, 0.1), (0.36, 0.1), (False, False))
    out.append(("/truth", t, tru))
    return out


def pct(values: list[float], p: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(p * len(s)))]


def fmt(values_ns: list[float]) -> str:
    return (f"median {statistics.median(values_ns) / 1e3:7.2f} us  p90 {pct(values_ns, 0.9) / 1e3:7.2f}  "
            f"p99 {pct(values_ns, 0.99) / 1e3:7.2f}  max {max(values_ns) / 1e3:8.1f}  "
            f"mean {statistics.fmean(values_ns) / 1e3:6.2f}")


class _Append:
    """Floor: what storing the tuple costs at all."""

    def __init__(self) -> None:
        self.buf: list = []

    def write(self, topic, t, values) -> None:
        self.buf.append((topic, t, values))

    def close(self) -> None:
        pass


def paced(writer, cycles: list[list[tuple[str, int, tuple]]], per_call: bool) -> list[float]:
    """Write at 1 kHz real time; cost in ns per write() call (per_call) or per cycle."""
    out: list[float] = []
    pc = time.perf_counter_ns
    write = writer.write
    t0 = pc()
    for k, recs in enumerate(cycles):
        deadline = t0 + k * MS
        now = pc()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        if per_call:
            for topic, t, values in recs:
                a = pc()
                write(topic, t, values)
                out.append(pc() - a)
        else:
            a = pc()
            for topic, t, values in recs:
                write(topic, t, values)
            out.append(pc() - a)
    return out


def bench_control_thread(seconds: float, tmp: Path) -> None:
    rng = random.Random(1)
    cycles = [synthetic_cycle(k, rng) for k in range(int(seconds * 1000))]
    pc = time.perf_counter_ns
    timer = [0.0] * 20000
    for i in range(len(timer)):
        a = pc()
        timer[i] = pc() - a
    print(f"\n== control thread, 1 kHz paced, {len(cycles)} cycles x 7 records "
          f"(timer overhead {statistics.median(timer):.0f} ns, included below)")
    results = {}
    for name, make in (
        ("list.append (floor)", lambda mode: _Append()),
        ("LogWriter.write", lambda mode: LogWriter(tmp / f"bench_proc_{mode}.mcap", TYPES, {"bench": "1"})),
        ("InlineLogWriter.write", lambda mode: InlineLogWriter(tmp / f"bench_inline_{mode}.mcap", TYPES, {"bench": "1"})),
    ):
        line = f"  {name:22s}"
        for per_call in (False, True):
            w = make("call" if per_call else "cycle")  # a log is never overwritten: one file each
            costs = paced(w, cycles, per_call)
            w.close()
            dropped = getattr(w, "dropped_records", 0)
            if not per_call:
                results[name] = (statistics.median(costs), statistics.fmean(costs), pct(costs, 0.99))
            print(f"{line} per {'call ' if per_call else 'cycle'}: {fmt(costs)}  dropped {dropped}")
            line = " " * len(line)
    base = results["list.append (floor)"]
    lw = results["LogWriter.write"]
    inl = results["InlineLogWriter.write"]
    print(f"  per cycle, LogWriter: median {lw[0] / 1e3:.1f} us, mean {lw[1] / 1e3:.1f} us "
          f"(= {lw[1] / 1e3:.1f} % of a 100 us cycle); floor ratio {lw[0] / base[0]:.1f}x; "
          f"Inline/LogWriter: median {inl[0] / lw[0]:.1f}x, p99 {inl[2] / lw[2]:.1f}x")


def bench_throughput(n_cycles: int, tmp: Path) -> None:
    rng = random.Random(2)
    cycles = [synthetic_cycle(k, rng) for k in range(n_cycles)]
    n = sum(len(c) for c in cycles)
    print(f"\n== writer process throughput ({n} records, unpaced, on_full='block')")
    for run in (1, 2):
        t = time.perf_counter()
        w = LogWriter(tmp / "thr.mcap", TYPES, {"bench": "1"}, on_full="block")
        t_start = time.perf_counter() - t
        t = time.perf_counter()
        for recs in cycles:
            for topic, tt, values in recs:
                w.write(topic, tt, values)
        s = w.close()
        wall = time.perf_counter() - t
        print(f"  run {run}: writer process start {t_start * 1e3:6.1f} ms; end to end {n / wall:9.0f} records/s "
              f"({n_cycles / wall / 1000:5.1f}x real time at 1 kHz); writer busy {s.writer_busy_s:.3f} s -> "
              f"{n / s.writer_busy_s:9.0f} records/s ({s.writer_busy_s / n * 1e6:.2f} us/record)")


def bench_encode(n_cycles: int) -> None:
    rng = random.Random(3)
    cycles = [synthetic_cycle(k, rng) for k in range(n_cycles)]
    encs = {topic: _Encoder(topic, rt, 1) for topic, rt in TYPES.items()}
    print("\n== protobuf encode per record (writer process side)")
    for topic in ("/cycle", "/can", "/truth"):
        recs = [v for c in cycles for (tp, _, v) in c if tp == topic]
        enc = encs[topic]
        t = time.perf_counter_ns()
        size = 0
        for v in recs:
            size += len(enc.encode(v))
        dt = (time.perf_counter_ns() - t) / len(recs)
        print(f"  {topic:7s} {dt / 1e3:5.2f} us/record, {size / len(recs):6.1f} bytes")


def bench_compression(n_cycles: int, tmp: Path) -> None:
    import lz4.frame
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    rng = random.Random(4)
    cycles = [synthetic_cycle(k, rng) for k in range(n_cycles)]
    n = sum(len(c) for c in cycles)
    print(f"\n== compression and chunk size ({n_cycles} cycles; file sizes, then compressor cost per chunk)")
    for comp, chunk in (("none", 32768), ("lz4", 32768), ("zstd", 32768), ("zstd", 16384), ("zstd", 65280)):
        path = tmp / f"comp_{comp}_{chunk}.mcap"
        w = InlineLogWriter(path, TYPES, {"bench": "1"}, compression=comp, chunk_size_bytes=chunk)
        for recs in cycles:
            for topic, tt, values in recs:
                w.write(topic, tt, values)
        s = w.close()
        size = os.path.getsize(path)
        print(f"  {comp:4s} chunk {chunk // 1024:2d} KiB: {size / 1e6:6.2f} MB, {size / n_cycles:6.0f} B/cycle, "
              f"{s.chunks:4d} chunks ({n_cycles / s.chunks:5.1f} ms of log each)")
    raw = [r.data for r in StreamReader(open(tmp / "comp_none_32768.mcap", "rb"), emit_chunks=True).records
           if isinstance(r, Chunk)]
    total = sum(map(len, raw))
    for name, fn in (
        ("lz4.frame", lz4.frame.compress),
        ("zstd level 1", zstandard.ZstdCompressor(level=1).compress),
        ("zstd level 3", zstandard.ZstdCompressor(level=3).compress),
    ):
        best = min(_time_all(fn, raw) for _ in range(3))
        ratio = total / sum(len(fn(b)) for b in raw)
        print(f"  {name:12s}: {best / len(raw) / 1e3:6.1f} us per {total / len(raw) / 1024:.0f} KiB chunk "
              f"({best / n / 1e3:.2f} us/record), ratio {ratio:.2f}")


def _time_all(fn, blobs) -> int:
    t = time.perf_counter_ns()
    for b in blobs:
        fn(b)
    return time.perf_counter_ns() - t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="paced run length per writer")
    ap.add_argument("--quick", action="store_true", help="short runs")
    args = ap.parse_args(argv)
    seconds = 1.0 if args.quick else args.seconds
    n = 2000 if args.quick else 10_000
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bench_control_thread(seconds, tmp)
        bench_throughput(n, tmp)
        bench_encode(n)
        bench_compression(n, tmp)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
