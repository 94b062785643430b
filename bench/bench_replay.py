"""Replay throughput: `diagd replay` (the whole diagnosis) beside `cantools decode` and python-can's
`LogReader` alone, on the same candump log, in the same run. Prints frames/s and ratios.

    .venv/bin/python bench/bench_replay.py [--samples N] [--repeat R]

Aims: diagd replay at least 5x faster than `cantools decode` (issue 4; issue 14: goal 10x).
Each tool is timed as a whole command (process start included) and, for the two Python ones,
also in-process, so start-up cost is visible separately. diagd replay runs three ways: warm
(the compiled kernels from their cache, the usual case), cold (an empty cache: the first run
after install compiles them) and DIAGD_NO_JIT=1 (the numpy path). Times are medians of R runs;
cantools and diagd (warm) run in turn, round by round, so that the machine's load weighs on
both alike, and the ratio of each round is printed too.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

from diagd.can.dbc import default_dbc_path

BIN = Path(sys.executable).parent


def best_of(fn, repeat: int) -> float:
    """The median wall time of ``repeat`` runs (the name is older than the median)."""
    return statistics.median(round_robin([fn], repeat)[0])


def round_robin(fns, repeat: int) -> list[list[float]]:
    """Wall times of ``repeat`` rounds, each running every one of ``fns`` once, in turn: on a
    shared machine a change of load then slows all of them alike, so their ratio holds."""
    out: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for times, fn in zip(out, fns, strict=True):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--samples", type=int, default=30000, help="samples in the log (2 frames each)")
    ap.add_argument("--repeat", type=int, default=3, help="best of R runs")
    args = ap.parse_args()
    # What an install runs: modules from their bytecode (pip writes it for site-packages, an
    # editable install writes diagd's on its first run), not compiled from source each run.
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

    from virtual_ecu.record import record
    from virtual_ecu.scenario import load_scenario

    tmp = Path(tempfile.mkdtemp(prefix="bench-replay-"))
    log = tmp / "run.log"
    sc = load_scenario("paper")
    sc = dataclasses.replace(sc, samples=args.samples, faults=())
    record(sc, log)
    n_frames = sum(1 for _ in log.open())
    tiny = tmp / "tiny.log"
    tiny.write_text("".join(log.open().readlines()[:2]))
    print(f"log: {n_frames} frames ({args.samples} samples), {log.stat().st_size / 1e6:.1f} MB")
    dbc = str(default_dbc_path())

    def cantools_decode(path: Path) -> None:
        with path.open() as fin:
            subprocess.run(
                [BIN / "cantools", "decode", dbc], stdin=fin, stdout=subprocess.DEVNULL, check=True
            )

    def diagd_replay(path: Path, env: dict | None = None) -> None:
        subprocess.run(
            [BIN / "diagd", "replay", str(path), "--trace", str(tmp / "trace.csv"), "-q"],
            check=True,
            env=env,
        )

    base_env = {k: v for k, v in os.environ.items() if k != "DIAGD_NO_JIT"}
    numpy_env = dict(base_env, DIAGD_NO_JIT="1")

    def diagd_cold() -> None:  # a fresh, empty compile cache each time
        with tempfile.TemporaryDirectory(prefix="bench-kernels-") as cache:
            diagd_replay(log, dict(base_env, NUMBA_CACHE_DIR=cache, DIAGD_KERNEL_CACHE_DIR=cache))

    def logreader() -> None:
        for _ in can.LogReader(str(log)):
            pass

    def replay_inprocess() -> None:
        from diagd.can.decoder import FrameDecoder
        from diagd.cli.replay import register  # noqa: F401  (import cost outside timing)
        from diagd.dtc.manager import DtcManager
        from diagd.runtime.bulk_replay import replay_batch
        from diagd.runtime.session import DiagSession
        from diagd.runtime.trace import TraceWriter

        s = DiagSession(decoder=FrameDecoder(), diagnoser=DIAG, dtc=DtcManager())
        DIAG.reset()
        tw = TraceWriter(tmp / "trace2.csv")
        replay_batch([log], s, trace=tw)
        tw.close()

    from diagd.diagnosis.pipeline import Diagnoser

    global DIAG
    DIAG = Diagnoser.from_file()

    rows = []
    diagd_replay(log, base_env)  # fills the cache if it is empty (not timed)
    # the two commands in turn (see round_robin), and their start-up (a 2-frame log) likewise
    ct_runs, dr_runs = round_robin(
        [lambda: cantools_decode(log), lambda: diagd_replay(log, base_env)], args.repeat
    )
    t_ct, t_dr = statistics.median(ct_runs), statistics.median(dr_runs)
    t_ct0, t_dr0 = (
        statistics.median(ts)
        for ts in round_robin(
            [lambda: cantools_decode(tiny), lambda: diagd_replay(tiny, base_env)], args.repeat
        )
    )
    per_round = sorted(c / d for c, d in zip(ct_runs, dr_runs, strict=True))
    t_cold = best_of(diagd_cold, args.repeat)
    t_np = best_of(lambda: diagd_replay(log, numpy_env), args.repeat)
    t_lr = best_of(logreader, args.repeat)
    replay_inprocess()  # loads the compiled kernels once (not timed)
    t_ri = best_of(replay_inprocess, args.repeat)
    rows.append(("cantools decode (command)", t_ct, t_ct - t_ct0))
    rows.append(("python-can LogReader alone (in-process)", t_lr, t_lr))
    rows.append(("diagd replay --trace (command), warm", t_dr, t_dr - t_dr0))
    rows.append(("diagd replay --trace, cold (first compile)", t_cold, t_cold - t_dr0))
    rows.append(("diagd replay --trace, DIAGD_NO_JIT=1", t_np, t_np - t_dr0))
    rows.append(("diagd replay, in-process (no start-up)", t_ri, t_ri))
    print(f"\n{'what':<42} {'wall s':>8} {'frames/s':>11} {'excl. start-up':>15}")
    for name, t, t_net in rows:
        net = n_frames / t_net if t_net > 0 else float("nan")
        print(f"{name:<42} {t:8.3f} {n_frames / t:11,.0f} {net:15,.0f}")
    print(
        f"\ndiagd replay vs cantools decode: {t_ct / t_dr:.2f}x as commands, "
        f"{(t_ct - t_ct0) / (t_dr - t_dr0):.2f}x excluding start-up "
        f"(start-up: cantools {t_ct0:.2f} s, diagd {t_dr0:.2f} s)"
    )
    print(
        f"  per round (the two commands one after the other): median "
        f"{statistics.median(per_round):.2f}x, {per_round[0]:.2f}-{per_round[-1]:.2f}x "
        f"over {len(per_round)} rounds (load {os.getloadavg()[0]:.1f})"
    )
    print(
        f"  cold (first run after install): {t_ct / t_cold:.2f}x; numpy path (DIAGD_NO_JIT=1): "
        f"{t_ct / t_np:.2f}x"
    )
    print(f"diagd replay vs LogReader alone: {t_lr / t_ri:.2f}x (in-process)")
    return 0


DIAG = None

if __name__ == "__main__":
    sys.exit(main())
