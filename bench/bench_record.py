"""Real-time factor of the virtual ECU: engine seconds simulated per wall-clock second.

Prints, for the paper scenario (6000 samples = 120 s of engine time):
  simulate()            the engine model, sensors and faults alone
  record() to .log      simulate + encode + E2E + write candump -L (the figure for the README)
  encode only           the struct encoder, and its peer in the same run: cantools encode + E2E
  CLI cold start        `virtual-ecu record` as a fresh process (imports included), once
  pacing (--pacing S)   S seconds of `broadcast` at real time on a virtual bus: period and
                        lateness against the absolute schedule, from the receiver's timestamps

Best of N repetitions (the machine is shared; the best is the least disturbed). Target: record
>= 200x real time.

    .venv/bin/python bench/bench_record.py [--repeat 5] [--pacing 10]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, load_database
from virtual_ecu.frames import FrameEncoder, iter_payloads
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times), sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument(
        "--pacing", type=float, default=0.0, metavar="S", help="also measure pacing for S s"
    )
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    engine_s = sc.duration_s
    simulate(sc.with_seed(sc.seed + 1000))  # warm up imports and caches

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.log"
        t_sim, m_sim = best(lambda: simulate(sc), args.repeat)
        t_rec, m_rec = best(lambda: record(sc, out), args.repeat)
        result = simulate(sc)
        enc = FrameEncoder()
        t_enc, _ = best(lambda: sum(1 for _ in iter_payloads(result, enc)), args.repeat)

        db = load_database()
        ap_msg, ac_msg = (
            db.get_message_by_frame_id(AIRPATH_ID),
            db.get_message_by_frame_id(ACTUATION_ID),
        )
        prof = e2e_profiles(db)
        cols = list(
            zip(
                result.map_kpa.tolist(),
                result.mat_degc.tolist(),
                result.speed_rpm.tolist(),
                result.throttle_deg.tolist(),
                result.fuel_gps.tolist(),
                strict=True,
            )
        )

        def cantools_encode():
            for k, (m, t, s, a, f) in enumerate(cols):
                c = k % 16
                prof[AIRPATH_ID].protect(
                    ap_msg.encode(
                        {
                            "CRC": 0,
                            "AliveCounter": c,
                            "ManifoldPressure": m,
                            "ManifoldTemperature": t,
                            "EngineSpeed": s,
                        }
                    ),
                    c,
                )
                prof[ACTUATION_ID].protect(
                    ac_msg.encode(
                        {"CRC": 0, "AliveCounter": c, "ThrottleAngle": a, "FuelMassFlow": f}
                    ),
                    c,
                )

        t_peer, _ = best(cantools_encode, max(1, args.repeat // 2))

        script = Path(sys.executable).with_name("virtual-ecu")
        t = time.perf_counter()
        subprocess.run(
            [str(script), "record", "--scenario", args.scenario, "--out", str(out)],
            check=True,
            capture_output=True,
        )
        t_cli = time.perf_counter() - t

    n = sc.samples
    print(f"scenario {sc.name}: {n} samples = {engine_s:g} s of engine time, best of {args.repeat}")
    print(
        f"simulate()          {t_sim:7.3f} s  (median {m_sim:.3f})  {engine_s / t_sim:7.0f}x real time"
    )
    print(
        f"record() to .log    {t_rec:7.3f} s  (median {m_rec:.3f})  {engine_s / t_rec:7.0f}x real time"
        f"   target >= 200x: {'met' if engine_s / t_rec >= 200 else 'NOT met'}"
    )
    print(f"encode, struct      {t_enc:7.3f} s  {2 * n / t_enc:9.0f} frames/s")
    print(
        f"encode, cantools    {t_peer:7.3f} s  {2 * n / t_peer:9.0f} frames/s"
        f"   (struct is {t_peer / t_enc:.1f}x faster)"
    )
    print(
        f"CLI record, cold    {t_cli:7.3f} s  {engine_s / t_cli:7.0f}x real time (imports included)"
    )
    if args.pacing > 0:
        pacing(sc, args.pacing)


def pacing(sc, seconds: float) -> None:
    import dataclasses

    import can
    import numpy as np

    from virtual_ecu.broadcast import broadcast

    n = max(2, int(seconds / sc.sample_time))
    short = dataclasses.replace(sc, samples=n, faults=())
    with can.Bus(interface="virtual", channel="bench-pacing") as rx:
        with can.Bus(interface="virtual", channel="bench-pacing") as tx:
            stats = broadcast(tx, short, speed=1.0)
        stamps = []
        while (m := rx.recv(0.5)) is not None:
            if m.arbitration_id == AIRPATH_ID:
                stamps.append(m.timestamp)
    t = np.array(stamps)
    period_ms = np.diff(t) * 1e3
    lateness_ms = ((t - t[0]) - np.arange(len(t)) * sc.sample_time) * 1e3
    print(
        f"pacing, {len(t)} samples at real time: period {period_ms.mean():.3f} ms mean, "
        f"{period_ms.std():.3f} sd, {period_ms.min():.2f}..{period_ms.max():.2f} ms; "
        f"lateness vs schedule {np.median(lateness_ms):.2f} ms median, {lateness_ms.max():.2f} max, "
        f"end drift {lateness_ms[-1]:.2f} ms; late samples {stats.late_samples}"
    )


if __name__ == "__main__":
    main()
