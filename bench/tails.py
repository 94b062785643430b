"""Fault-free samples detected after each fault window ends, paper.log, shipped default."""

import sys

import numpy as np

from diagd.cli.evaluate import align_truth, gap_restarts, load_log, read_truth
from diagd.diagnosis.pipeline import Diagnoser
from diagd.schema import NO_FAULT

a, _ = load_log([sys.argv[1]])
lab, _ = align_truth(a.time_s, sys.argv[2], read_truth(sys.argv[2]), counter=a.counter)
v = Diagnoser.from_file(None).run(a, restarts=gap_restarts(a.time_s))
det = v.detected & ~v.warming_up
free = lab == NO_FAULT
ends = [i for i in range(1, len(lab)) if lab[i] == NO_FAULT and lab[i - 1] != NO_FAULT]
total = 0
for e in ends:
    nxt = next((j for j in range(e, len(lab)) if lab[j] != NO_FAULT), len(lab))
    seg = np.flatnonzero(det[e:nxt])
    last = int(seg[-1]) + 1 if len(seg) else 0
    total += len(seg)
    print(
        f"after {lab[e - 1]:13s}: {len(seg):4d} detected, last {last} samples ({last * 0.02:.2f} s) after the end"
    )
print(
    "fault-free detected:",
    int((det & free).sum()),
    "of",
    int((free & ~v.warming_up).sum()),
    "; in tails:",
    total,
)
