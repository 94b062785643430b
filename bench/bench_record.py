"""Real-time factor of the virtual ECU: engine seconds simulated per wall-clock second.

Prints, for the paper scenario (6000 samples = 120 s of engine time):
  simulate()            the engine model, sensors and faults alone
  record() to .log      simulate + encode + E2E + write candump -L (the figure for the README)
  encode only           the struct encoder, and its peer in the same run: cantools encode + E2E
  CLI cold start        `virtual-ecu record` as a fresh process (imports included), once

Best of N repetitions (the machine is shared; the best is the least disturbed). Target: record
>= 200x real time.

    .venv/bin/python bench/bench_record.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from diagd.dbc import ACTUATION_ID, AIRPATH_ID, e2e_profiles, load_database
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


if __name__ == "__main__":
    main()
