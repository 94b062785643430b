"""Start-up: how long `diagd --help`, `diagd replay --help` and the daemon's start take.

    .venv/bin/python bench/bench_startup.py [--repeat N]

Each command runs N times as a fresh process (round robin, so a loaded machine slows all of them
alike); printed: the median wall time, and the ratio to the peer measured in the same run,
``python -c "import can"`` (python-can's own import: what any CAN tool pays before its first
frame). The floor, ``python -c pass`` (the interpreter alone), is printed too. For each command
the heavy libraries it imported are listed (``-X importtime``): `diagd --help` and `diagd
replay --help` should import none of them; replay of a 2-frame log (its start-up, issue 14)
imports numpy (python-can and cantools only on the first run with a DBC, which fills the DBC
layout cache, diagd/can/dbc_cache.py); the daemon python-can, cantools, numpy and numba for its
compiled step.

The daemon's start is ``diagd -i virtual --no-uds --duration 0.01``: options, DBC, model, the
compiled step's load (numba, from its cache), the DTC store, the bus, READY, then an immediate
stop. Before the numba cache exists the first run compiles (seconds); run the script twice, or
see bench/bench_core.py for the cold figure.

``--against REV [REV ...]`` also times the 2-frame replay of other git revisions, each checked
out in a temporary worktree, beside this tree's, round by round (the same interpreter and venv,
``PYTHONPATH`` to each tree, the working directory outside both), and prints this tree's median
as a ratio to each: issue 14 asks for half the start-up of the tree it measured,
``--against de7ef1e``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# scipy's package core (9 ms) comes with numba's import; its linalg or stats would be heavy
HEAVY = ("numba", "scipy.linalg", "scipy.stats", "matplotlib", "dask", "pyarrow", "pandas",
         "cantools", "can", "numpy")  # fmt: skip


def commands(tmp: Path) -> dict[str, list[str]]:
    import dataclasses

    from virtual_ecu.record import record
    from virtual_ecu.scenario import load_scenario

    py = sys.executable
    store = str(tmp / "dtc.sqlite3")
    log = tmp / "two.log"  # one sample: replay's start-up and little else
    record(dataclasses.replace(load_scenario("healthy"), samples=1), log)
    daemon = [py, "-m", "diagd", "-i", "virtual", "--no-uds", "--store", store, "--duration", "0.01",
              "-q"]  # fmt: skip
    return {
        "python -c pass (floor)": [py, "-c", "pass"],
        'python -c "import can" (peer)': [py, "-c", "import can"],
        "diagd --help": [py, "-m", "diagd", "--help"],
        "diagd replay --help": [py, "-m", "diagd", "replay", "--help"],
        "diagd replay, a 2-frame log": [py, "-m", "diagd", "replay", "-q", str(log)],
        "diagd daemon start + stop (virtual bus)": daemon,
    }


def run_once(cmd: list[str], env: dict[str, str] | None = None, cwd: Path | None = None) -> float:
    t = time.perf_counter()
    r = subprocess.run(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd
    )
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr.strip()}")
    return dt


def heavy_imports(cmd: list[str]) -> list[str]:
    """The HEAVY modules the command imports (from ``-X importtime``)."""
    r = subprocess.run(
        [cmd[0], "-X", "importtime", *cmd[1:]],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    seen = set()
    for line in r.stderr.splitlines():
        if line.startswith("import time:") and line.count("|") == 2:
            seen.add(line.rsplit("|", 1)[1].strip())
    return [m for m in HEAVY if m in seen]


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeat", type=int, default=7, help="runs of each command (median)")
    ap.add_argument(
        "--against", nargs="+", metavar="REV", default=[],
        help="git revisions whose 2-frame replay to time beside this tree's (e.g. de7ef1e)",
    )  # fmt: skip
    args = ap.parse_args()
    # What an install runs: modules from their bytecode (pip writes it for site-packages, an
    # editable install writes diagd's on its first run), not compiled from source each run.
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    tmp = Path(tempfile.mkdtemp(prefix="bench-startup-"))
    cmds = commands(tmp)
    for cmd in cmds.values():  # warm the page cache and numba's cache; not counted
        run_once(cmd)
    times: dict[str, list[float]] = {name: [] for name in cmds}
    for _ in range(args.repeat):
        for name, cmd in cmds.items():
            times[name].append(run_once(cmd))
    med = {name: statistics.median(ts) for name, ts in times.items()}
    peer = med['python -c "import can" (peer)']
    print(f"start-up, median of {args.repeat} fresh processes each (load {os.getloadavg()[0]:.1f})")
    for name, cmd in cmds.items():
        heavy = heavy_imports(cmd) if "diagd" in name else []
        print(
            f"  {name:<42} {1e3 * med[name]:7.0f} ms  = {med[name] / peer:4.2f}x the peer"
            + (f"  imports: {', '.join(heavy) or 'none of ' + '/'.join(HEAVY)}" if heavy or
               "diagd" in name else "")
        )  # fmt: skip
    if args.against:
        against(cmds["diagd replay, a 2-frame log"], args.against, args.repeat, tmp)
    return 0


def against(cmd: list[str], revs: list[str], repeat: int, tmp: Path) -> None:
    """The 2-frame replay of this tree and of each of ``revs``, rounds interleaved."""
    repo = Path(__file__).resolve().parents[1]
    trees = {"this tree": repo}
    try:
        for rev in revs:
            where = tmp / f"tree-{rev}"
            subprocess.run(
                ["git", "-C", str(repo), "worktree", "add", "--detach", "-f", str(where), rev],
                check=True, capture_output=True,
            )  # fmt: skip
            trees[rev] = where
        envs = {name: {**os.environ, "PYTHONPATH": str(path)} for name, path in trees.items()}
        for name in trees:  # each tree's bytecode written, caches filled; not counted
            run_once(cmd, envs[name], tmp)
        times: dict[str, list[float]] = {name: [] for name in trees}
        for _ in range(repeat):
            for name in trees:
                times[name].append(run_once(cmd, envs[name], tmp))
        med = {name: statistics.median(ts) for name, ts in times.items()}
        low = {name: min(ts) for name, ts in times.items()}
        print(f"2-frame replay against other trees, {repeat} rounds (median; fastest):")
        for name in trees:
            ratio = (
                ""
                if name == "this tree"
                else f"  this tree = {med['this tree'] / med[name]:.3f}x"
                f" ({low['this tree'] / low[name]:.3f}x of the fastest)"
            )
            print(f"  {name:<12} {1e3 * med[name]:5.0f} ms; {1e3 * low[name]:5.0f} ms{ratio}")
    finally:
        for name, path in trees.items():
            if name != "this tree":
                subprocess.run(
                    ["git", "-C", str(repo), "worktree", "remove", "--force", str(path)],
                    capture_output=True,
                )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
