"""Benchmark: `hardware.kwr75b.FrameParser` throughput in frames/s, clean and with planted faults.

    python benchmarks/ft_parser.py                    # 200 000 frames, 4 KiB reads
    python benchmarks/ft_parser.py --frames 1000000 --chunk 512 --json out.json

Three figures. "clean" and "faulty" time the parser alone: the stream is built once (frames of a varying
wrench, or `FaultInjector` output with every framing and payload fault at `--fault-rate` each) and fed in
`--chunk`-byte pieces, the way the driver's reader gets it from a socket or serial port; the figure is the
median over `--repeats` passes of delivered plus rejected frames per second of parser time. "driver" times
the whole `KWR75B` reader (parse, scale to N, stamp, queue) on the clean stream served from memory by a
loopback transport, from `start()` until the last sample is out. The KWR75B streams at about 1 kHz, so
anything above that leaves the reader thread idle most of the time. Pin it to one core with `taskset -c 1`.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

from hardware.ft_emulator import FaultInjector, FaultPlan
from hardware.kwr75b import KWR75B, FrameParser, encode_frame

FAULTS = ("corrupt", "short", "shift", "nan", "garbage", "drop")


def clean_stream(count: int) -> bytes:
    phases = np.linspace(0.0, 20.0, count)
    return b"".join(encode_frame([np.sin(phase), np.cos(phase), 3.0, 0.1, -0.2, 0.05]) for phase in phases)


def faulty_stream(count: int, rate: float, seed: int = 2026) -> bytes:
    injector = FaultInjector(FaultPlan(rates={kind: rate for kind in FAULTS}, seed=seed))
    wrench = np.array([1.0, -2.0, 3.0, 0.1, -0.2, 0.05])
    return b"".join(injector.render(injector.fault_at(slot), wrench) for slot in range(count))


def frames_per_second(stream: bytes, chunk: int, repeats: int) -> tuple:
    rates = []
    for _ in range(repeats):
        parser = FrameParser()
        pieces = [stream[start:start + chunk] for start in range(0, len(stream), chunk)]
        began = time.perf_counter()
        for piece in pieces:
            parser.feed(piece)
        elapsed = time.perf_counter() - began
        rates.append(parser.frames_seen / elapsed)
    return statistics.median(rates), parser.counters()


class MemoryTransport:
    """Serves a byte string in fixed pieces, then reports nothing more (a read timeout)."""

    def __init__(self, stream: bytes, chunk: int):
        self._pieces = [stream[start:start + chunk] for start in range(0, len(stream), chunk)]
        self._next = 0

    def open(self) -> None:
        pass

    def write(self, data: bytes) -> None:
        pass

    def read(self, max_bytes: int) -> bytes:
        if self._next < len(self._pieces):
            self._next += 1
            return self._pieces[self._next - 1]
        time.sleep(0.001)
        return b""

    def close(self) -> None:
        pass


def driver_frames_per_second(stream: bytes, chunk: int, repeats: int) -> float:
    count = len(stream) // 28
    rates = []
    for _ in range(repeats):
        sensor = KWR75B(MemoryTransport(stream, chunk), history=count)
        began = time.perf_counter()
        sensor.start()
        while sensor.latest() is None or sensor.latest().sequence < count:
            time.sleep(0.0005)
        elapsed = time.perf_counter() - began
        sensor.stop()
        rates.append(count / elapsed)
    return statistics.median(rates)


def main() -> None:
    arguments = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    arguments.add_argument("--frames", type=int, default=200_000)
    arguments.add_argument("--chunk", type=int, default=4096, help="bytes per feed call")
    arguments.add_argument("--fault-rate", type=float, default=0.01, help="per-slot rate of each fault kind")
    arguments.add_argument("--repeats", type=int, default=5)
    arguments.add_argument("--json", help="also write the results here")
    options = arguments.parse_args()

    results = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
               "frames": options.frames, "chunk_bytes": options.chunk}
    clean = clean_stream(options.frames)
    for name, stream in (("clean", clean), ("faulty", faulty_stream(options.frames, options.fault_rate))):
        rate, counters = frames_per_second(stream, options.chunk, options.repeats)
        results[name] = {"frames_per_s": rate, "counters": counters}
        print(f"{name:>6}: {rate:12,.0f} frames/s  ({counters})")
    rate = driver_frames_per_second(clean, options.chunk, options.repeats)
    results["driver"] = {"frames_per_s": rate}
    print(f"driver: {rate:12,.0f} frames/s  (parse + N + stamp + queue, reader thread)")
    if options.json:
        with open(options.json, "w") as stream:
            json.dump(results, stream, indent=2)


if __name__ == "__main__":
    main()
