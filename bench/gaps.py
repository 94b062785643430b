"""Missing samples: detections on the healthy scenario (seed 2) and fault-free settled samples of
the paper scenario (seed 1, 150 samples after each fault end left out) with 3 % of samples removed
at random or 60 bursts of 2-10, removal seeds 0-5, shipped default; and the same healthy bursts
(seed 1) with the gaps hidden (time and counters renumbered), i.e. without bridging."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "diagnosis"))
from test_gaps import _arrays, _keep_bursts, _keep_random

from diagd.diagnosis.pipeline import Diagnoser
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

d = Diagnoser.from_file()
h, p = simulate(load_scenario("healthy")), simulate(load_scenario("paper"))
lab = np.asarray(p.fault, dtype=object)
settled = lab == "none"
for e in [i for i in range(1, len(lab)) if lab[i] == "none" and lab[i - 1] != "none"]:
    settled[e : e + 150] = False
for kind, keepf in (
    ("random 3 %", lambda n, s: _keep_random(n, 0.03, s)),
    ("60 bursts", lambda n, s: _keep_bursts(n, 60, s)),
):
    for name, r, sel in (("healthy", h, None), ("paper", p, settled)):
        far = []
        for s in range(6):
            keep = keepf(len(r.time_s), s)
            v = d.run(_arrays(r, keep))
            ok = ~v.warming_up & (sel[keep] if sel is not None else True)
            far.append(int((v.detected & ok).sum()))
        print(f"{kind:10s} {name:7s}: detected fault-free samples per removal seed 0-5: {far}")
keep = _keep_bursts(len(h.time_s), 60, 1)
a = _arrays(h, keep)
a["time_s"] = h.time_s[0] + 0.02 * np.arange(len(a["time_s"]))
a["counter"] = np.arange(len(a["time_s"])) % 16
print("healthy, 60 bursts (removal seed 1), gaps hidden: detected", int((d.run(a).detected).sum()))
