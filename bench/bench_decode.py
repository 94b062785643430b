"""Input side throughput: candump log -> checked samples, beside cantools and python-can.

Writes a candump -L log of ECM_AirPath/ECM_Actuation pairs (python-can writer format, with a
DIAG_Residuals frame per sample as a live bus has) and times, on that same file:

- ``cantools decode dbc/engine.dbc < log`` (the CLI, a subprocess; no checks, no pairing);
- ``can.LogReader`` alone (python-can's parser, no decoding);
- ``diagd.can.logs.iter_log_frames`` (checked line by line, ``can.Message`` out);
- ``iter_log_frames`` + ``FrameDecoder.feed`` (the per-frame path the live daemon uses);
- ``diagd.can.bulk.read_samples`` (the numpy batch path);
- per-call costs: table CRC vs cantools' profile 2 CRC, struct decode vs ``db.decode_message``.

Usage: ``.venv/bin/python bench/bench_decode.py [--samples N] [--repeat R]``. Prints lines/s and
ratios against ``cantools decode`` measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import random
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

import can
from cantools.autosar.end_to_end import compute_profile2_crc

from diagd.can.bulk import read_samples
from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, default_dbc_path, e2e_profiles, load_database
from diagd.can.decoder import FrameDecoder
from diagd.can.e2e import profile2_crc
from diagd.can.logs import iter_log_frames


def write_log(path: Path, n_samples: int, seed: int = 1) -> int:
    db = load_database()
    prof = e2e_profiles(db)
    ap_msg = db.get_message_by_name("ECM_AirPath")
    act_msg = db.get_message_by_name("ECM_Actuation")
    res_msg = db.get_message_by_name("DIAG_Residuals")
    rng = random.Random(seed)
    w = can.CanutilsLogWriter(path, channel="vcan0")
    t0 = 1436509052.0
    lines = 0
    for i in range(n_samples):
        c, t = i & 0x0F, t0 + 0.02 * i
        ap = ap_msg.encode(
            {
                "CRC": 0,
                "AliveCounter": 0,
                "ManifoldPressure": rng.uniform(20, 100),
                "ManifoldTemperature": rng.uniform(10, 50),
                "EngineSpeed": rng.uniform(800, 6000),
            },
            strict=False,
        )
        act = act_msg.encode(
            {
                "CRC": 0,
                "AliveCounter": 0,
                "ThrottleAngle": rng.uniform(5, 80),
                "FuelMassFlow": rng.uniform(0.1, 3),
            },
            strict=False,
        )
        res = res_msg.encode(
            {"ResSpeed": 0.1, "ResPressure": -0.2, "ResTemperature": 0.0, "ResCombined": 0.3}
        )
        for fid, data, dt in (
            (AIRPATH_ID, prof[AIRPATH_ID].protect(ap, c), 0.0),
            (ACTUATION_ID, prof[ACTUATION_ID].protect(act, c), 0.0004),
            (res_msg.frame_id, res, 0.0011),
        ):
            w.on_message_received(
                can.Message(arbitration_id=fid, data=data, timestamp=t + dt, is_extended_id=False)
            )
            lines += 1
    w.stop()
    return lines


def best(fn, repeat: int) -> tuple[float, float]:
    """Best (wall s, CPU s) of ``repeat`` runs; CPU includes child processes (cantools CLI).

    CPU time is the steadier figure on a shared machine; wall time is what a user waits.
    """
    walls, cpus = [], []
    for _ in range(repeat):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        child = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
        cpus.append(time.process_time() - c0 + child)
    return min(walls), min(cpus)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=40000, help="samples in the log (3 lines each)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (best is kept)")
    ap.add_argument(
        "--log", type=Path, help="use this candump log instead (e.g. from virtual-ecu record)"
    )
    args = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="diagd-bench-"))
    try:
        if args.log is not None:
            log = args.log
            lines = log.read_bytes().count(b"\n")
            args.samples = len(read_samples(log)[0])
        else:
            log = tmp / "bench.log"
            lines = write_log(log, args.samples)
        size_mb = log.stat().st_size / 1e6
        print(f"log: {log.name}, {lines} lines ({args.samples} samples), {size_mb:.1f} MB")

        results: dict[str, float] = {}

        cantools_exe = shutil.which("cantools") or str(Path(sys.executable).parent / "cantools")
        if os.path.exists(cantools_exe):

            def run_cantools():
                with open(log, "rb") as f:
                    subprocess.run(
                        [cantools_exe, "decode", str(default_dbc_path())],
                        stdin=f,
                        stdout=subprocess.DEVNULL,
                        check=True,
                    )

            results["cantools decode (CLI)"] = best(run_cantools, max(1, args.repeat - 1))

        results["can.LogReader alone"] = best(
            lambda: sum(1 for _ in can.LogReader(log)), args.repeat
        )
        results["diagd iter_log_frames"] = best(
            lambda: sum(1 for _ in iter_log_frames(log)), args.repeat
        )

        def per_frame():
            dec = FrameDecoder()
            feed = dec.feed
            n = sum(1 for m in iter_log_frames(log) if feed(m) is not None)
            assert n == args.samples, n

        results["diagd iter_log_frames + feed"] = best(per_frame, args.repeat)

        def batch():
            s, st = read_samples(log)
            assert len(s) == args.samples, st

        results["diagd read_samples (batch)"] = best(batch, args.repeat)

        ref = results.get("cantools decode (CLI)")
        print(
            f"{'what':30s} {'wall s':>7s} {'CPU s':>7s} {'lines/s (CPU)':>14s} "
            f"{'vs cantools: wall':>18s} {'CPU':>7s}"
        )
        for name, (wall, cpu) in results.items():
            rw = f"{ref[0] / wall:.2f}x" if ref else "n/a"
            rc = f"{ref[1] / cpu:.2f}x" if ref else "n/a"
            print(f"{name:30s} {wall:7.3f} {cpu:7.3f} {lines / cpu:14,.0f} {rw:>18s} {rc:>7s}")
        print(f"(load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores)")

        # per-call costs
        db = load_database()
        prof = e2e_profiles(db)
        payload = prof[AIRPATH_ID].protect(bytes(8), 3)
        n = 200_000
        t_ct = min(timeit.repeat(lambda: compute_profile2_crc(payload, 0x11), number=n, repeat=3))
        t_us = min(timeit.repeat(lambda: profile2_crc(payload, 0x11), number=n, repeat=3))
        print(
            f"CRC per frame: cantools {t_ct / n * 1e6:.2f} us, table {t_us / n * 1e6:.2f} us "
            f"({t_ct / t_us:.1f}x)"
        )
        dec = FrameDecoder()
        unpack = dec.airpath.unpack
        t_db = min(
            timeit.repeat(lambda: db.decode_message(AIRPATH_ID, payload), number=n, repeat=3)
        )
        t_st = min(timeit.repeat(lambda: unpack(payload), number=n, repeat=3))
        print(
            f"decode per frame: db.decode_message {t_db / n * 1e6:.2f} us, struct "
            f"{t_st / n * 1e6:.2f} us ({t_db / t_st:.1f}x)"
        )
        msgs = list(iter_log_frames(log))[: 3 * 10000]
        dec = FrameDecoder()
        _, t_feed = best(lambda: [dec.feed(m) for m in msgs], args.repeat)
        print(f"FrameDecoder.feed: {t_feed / len(msgs) * 1e6:.2f} us CPU per frame (mixed frames)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
