"""Full read cycle of the hand (both servos + latest FlX sample) against the pty emulators.

Prints cycles per second for Protocol 2.0 (one SYNC_READ) and 1.0 (one READ per servo), through
the real dynamixel_sdk and pyserial. The emulators run in a child process, as a real bus is a
separate device (in-process they would share the GIL with the driver's busy-wait).

    python benchmarks/drivers.py [--cycles 500] [--latency-ms 1] [--in-process]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time

import numpy as np


def _serve(protocol: float, link_dir: str, ready, stop) -> None:
    from hapticpose.drivers.emulators import DynamixelEmulator, FlxEmulator, default_servos

    dxl = DynamixelEmulator(protocol, default_servos(protocol), link_dir=link_dir).start()
    flx = FlxEmulator(rate_hz=100.0, rng=np.random.default_rng(0), link_dir=link_dir).start()
    ready.set()
    stop.wait(120)
    dxl.stop()
    flx.stop()


def bench(protocol: float, cycles: int, latency_ms: float, in_process: bool) -> dict:
    """Time ``cycles`` full read cycles; returns Hz and per-cycle ms statistics."""
    import tempfile
    from pathlib import Path

    from hapticpose.drivers.dynamixel.bus import BusConfig, DynamixelBus
    from hapticpose.drivers.flx.reader import FlxConfig, FlxReader
    from hapticpose.errors import HapticposeError

    link_dir = tempfile.mkdtemp(prefix="hapticpose-bench-")
    proc = stop = None
    devices = []
    if in_process:
        from hapticpose.drivers.emulators import DynamixelEmulator, FlxEmulator, default_servos

        devices = [DynamixelEmulator(protocol, default_servos(protocol), link_dir=link_dir).start(),
                   FlxEmulator(rate_hz=100.0, link_dir=link_dir).start()]
    else:
        ctx = mp.get_context("spawn")
        ready, stop = ctx.Event(), ctx.Event()
        proc = ctx.Process(target=_serve, args=(protocol, link_dir, ready, stop), daemon=True)
        proc.start()
        if not ready.wait(30):
            raise RuntimeError("emulators did not start")
    try:
        bus = DynamixelBus(BusConfig(port=str(Path(link_dir) / "dxl"), protocol=protocol,
                                     latency_timer_ms=latency_ms, retries=2)).open()
        reader = FlxReader(FlxConfig(port=str(Path(link_dir) / "flx"))).start()
        reader.wait_for_sample(2.0)
        for _ in range(20):  # warm up
            try:
                bus.read_state()
            except HapticposeError:
                pass
        times, failed = [], 0
        t_all = time.perf_counter()
        for _ in range(cycles):
            t0 = time.perf_counter()
            try:
                bus.read_state()
                reader.latest()
            except HapticposeError:
                failed += 1  # counted, never silently reused
            times.append(time.perf_counter() - t0)
        total = time.perf_counter() - t_all
        stats = bus.stats
        reader.stop()
        bus.close()
    finally:
        if stop is not None:
            stop.set()
            proc.join(10)
        for d in devices:
            d.stop()
    ms = np.array(times) * 1e3
    return {"protocol": protocol, "cycles": cycles, "hz": cycles / total,
            "ms_median": float(statistics.median(ms)), "ms_p99": float(np.percentile(ms, 99)),
            "ms_max": float(ms.max()), "retries": stats.retries, "timeouts": stats.timeouts,
            "corrupt": stats.corrupt, "failed_cycles": failed,
            "latency_timer_ms": latency_ms,
            "emulators": "in-process" if in_process else "child process"}


def main() -> None:
    """Run the benchmark for both protocols and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=500)
    p.add_argument("--latency-ms", type=float, default=1.0,
                   help="latency timer the reply timeout is built from (1 ms: tuned FTDI)")
    p.add_argument("--in-process", action="store_true", help="run the emulators in this process")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    results = [bench(proto, a.cycles, a.latency_ms, a.in_process) for proto in (2.0, 1.0)]
    if a.json:
        print(json.dumps(results, indent=2))
        return
    for r in results:
        ok = "meets" if r["hz"] >= 50 else "MISSES"
        print(f"Protocol {r['protocol']:.1f}: {r['hz']:.0f} Hz full read cycle (2 servos + FlX), "
              f"median {r['ms_median']:.2f} ms, p99 {r['ms_p99']:.2f} ms, "
              f"max {r['ms_max']:.2f} ms, "
              f"{r['retries']} retries / {r['timeouts']} timeouts / {r['corrupt']} corrupt / "
              f"{r['failed_cycles']} failed cycles over {r['cycles']} cycles "
              f"({r['emulators']} emulators, latency timer {r['latency_timer_ms']:g} ms) — "
              f"{ok} the 50 Hz target")


if __name__ == "__main__":
    main()
