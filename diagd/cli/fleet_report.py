"""`diagd fleet-report RESULTS --out DIR`: PNG figures of a fleet run's results."""

from __future__ import annotations

import argparse
from pathlib import Path

from diagd.cli.options import HelpFormatter, exit_codes

FIGURES = ("fleet_dtcs.png", "fleet_drift.png", "fleet_faults.png")

EPILOG = """\
Writes, from RESULTS/ of `diagd fleet`:
  fleet_dtcs.png     confirmed DTCs per vehicle (logs with each code confirmed)
  fleet_drift.png    per vehicle and log, the p99 residual as a share of the threshold, over time
  fleet_faults.png   vehicles x faults heat map
Needs pyarrow and matplotlib: pip install 'diagd[fleet,plot]'.

""" + exit_codes()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fleet-report",
        help="figures of `diagd fleet` results (DTCs, drift, vehicles x faults)",
        description="PNG figures of a fleet run's Parquet results.",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.add_argument("results", type=Path, metavar="RESULTS", help="the --out folder of diagd fleet")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder for the PNGs")
    p.add_argument("--limit", type=int, default=40, help="vehicles per figure at most")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from diagd.fleet.deps import require

    require("diagd fleet-report", ("pyarrow",))
    from diagd.fleet import plots, summary
    from diagd.fleet.store import ResultStore
    from diagd.views.plots import require_matplotlib, save

    require_matplotlib()
    store = ResultStore(args.results, lock=False)
    conf = summary.confirmed(store)
    shares = summary.log_shares(store)
    drift = summary.drifting(shares)
    every = store.current_logs(["vehicle"]).column("vehicle").to_pylist()
    vehicles, faults, counts = summary.fault_matrix(conf, [v for v in every if v])
    figs = (
        plots.dtcs_figure(conf, limit=args.limit),
        plots.drift_figure(shares, drift, limit=min(args.limit, 12)),
        plots.heatmap_figure(vehicles, faults, counts, limit=args.limit),
    )
    for name, fig in zip(FIGURES, figs, strict=True):
        print(save(fig, args.out / name))
    return 0
