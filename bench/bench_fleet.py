"""Fleet throughput: `diagd fleet`'s run loop on a LocalCluster of 1 and of 2 worker processes,
the same logs each time, and one core replaying them in-process without Dask for reference.

    .venv/bin/python bench/bench_fleet.py [--logs N] [--samples S] [--workers 1,2]

Prints, per cluster size: logs/s, frames/s, frames per worker-second, frames per worker
CPU-second (the workers' own CPU time, which other load on the machine does not dilute: the
figure to size a cluster with), and the scaling ratio (frames/s with the most workers over
frames/s with one). Cluster start-up and the workers'
first imports are timed apart (a warm-up task on every worker) and not counted. The logs are
one healthy virtual-ECU drive, copied N times with a comment line each (so each has its own
content hash and the same work). docs/fleet.md sizes a cluster from these figures.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def _warm() -> str:
    """Run on each worker: the imports and the DBC a first log would pay for."""
    from diagd.can.dbc import load_database
    from diagd.fleet import diagnose, task  # noqa: F401

    load_database()
    return "ok"


def _cpu() -> float:
    """Run on each worker: CPU seconds its process has used (user + system)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def make_logs(root: Path, n: int, samples: int) -> tuple[list[Path], int]:
    import dataclasses

    from virtual_ecu.record import record
    from virtual_ecu.scenario import load_scenario

    base = root / "base.log"
    sc = dataclasses.replace(load_scenario("healthy"), samples=samples)
    record(sc, base)
    data = base.read_bytes()
    frames = sum(1 for line in data.splitlines() if line.startswith(b"("))
    logs = []
    for k in range(n):
        p = root / "logs" / f"veh{k:03d}.log"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"# copy %d\n" % k + data)
        logs.append(p)
    return logs, frames


def run_once(logs: list[Path], workers: int, out: Path) -> dict:
    from diagd.fleet import runner, sources
    from diagd.fleet.store import ResultStore

    t0 = time.perf_counter()
    client, cluster = runner.connect(workers=workers)
    try:
        client.run(_warm)
        startup = time.perf_counter() - t0
        cpu0 = client.run(_cpu)
        own0 = time.process_time()
        with ResultStore(out) as st:
            srcs = sources.expand_sources([str(p) for p in logs])
            items = runner.plan(srcs, pattern=None, models=sources.ModelChoice(None, None),
                                dbc=sources.dbc_blob(None), done=set(), by_path={})  # fmt: skip
            stats = runner.run_fleet(items, total=len(srcs), client=client, store=st, done=set())
        cpu = sum(v - cpu0.get(k, 0.0) for k, v in client.run(_cpu).items())
        own = time.process_time() - own0  # client, scheduler and nannies (all in this process)
    finally:
        runner.close(client, cluster)
    assert stats.diagnosed == len(logs), stats
    return {"workers": workers, "startup_s": startup, "wall_s": stats.wall_s,
            "frames": stats.frames, "logs": stats.diagnosed, "cpu_s": cpu, "client_cpu_s": own}  # fmt: skip


def serial(logs: list[Path]) -> float:
    """(frames/s, frames per CPU-second) of one core replaying logs in this process, no Dask
    (after a warm-up)."""
    from diagd.fleet.diagnose import diagnose_log

    diagnose_log(logs[0])
    t0, c0 = time.perf_counter(), time.process_time()
    frames = sum(diagnose_log(p).frames for p in logs[:4])
    return frames / (time.perf_counter() - t0), frames / (time.process_time() - c0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--logs", type=int, default=16, help="logs per run")
    ap.add_argument("--samples", type=int, default=15000, help="samples per log (2 frames each)")
    ap.add_argument("--workers", default="1,2", help="cluster sizes, comma-separated")
    args = ap.parse_args()
    sizes = [int(w) for w in args.workers.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    try:
        logs, frames = make_logs(tmp, args.logs, args.samples)
        print(f"{args.logs} logs of {frames:,} frames ({args.samples:,} samples, "
              f"{args.samples * 0.02 / 60:.0f} min of driving) each; {os.cpu_count()} cores")  # fmt: skip
        fps1, cps1 = serial(logs)
        print(f"one core, in-process, no Dask: {fps1:,.0f} frames/s, "
              f"{cps1:,.0f} frames per CPU-second")  # fmt: skip
        rows = []
        for w in sizes:
            r = run_once(logs, w, tmp / f"res{w}")
            fps = r["frames"] / r["wall_s"]
            rows.append((w, fps))
            print(f"{w} worker(s): {r['logs'] / r['wall_s']:.2f} logs/s, {fps:,.0f} frames/s, "
                  f"{fps / w:,.0f} frames per worker-second, "
                  f"{r['frames'] / r['cpu_s']:,.0f} frames per worker CPU-second "
                  f"(cluster start + warm-up {r['startup_s']:.1f} s, not counted); busy "
                  f"{r['cpu_s'] / r['wall_s']:.2f} cores in the workers, "
                  f"{r['client_cpu_s'] / r['wall_s']:.2f} in the client")  # fmt: skip
        if len(rows) > 1:
            (w0, f0), (w1, f1) = rows[0], rows[-1]
            print(f"scaling {w0} -> {w1} workers: {f1 / f0:.2f}x (ideal {w1 / w0:.0f}x)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
