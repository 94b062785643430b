"""`diagd train` chooses the structure and calibrates the thresholds on the user's data, and
says so when that data is too short or misses part of the operating range."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diagd.cli import train as train_cli
from diagd.diagnosis import selection
from diagd.diagnosis.pipeline import io_arrays
from diagd.diagnosis.train import DEFAULT_MODEL, coverage_gaps
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

BIN = Path(sys.executable).parent


def test_cli_budget_default_is_the_library_default():
    assert train_cli.DEFAULT_BUDGET == selection.DEFAULT_BUDGET


def test_structure_search_is_deterministic_and_never_worse():
    sc = dataclasses.replace(load_scenario("healthy"), samples=2500)
    runs = [io_arrays(simulate(sc.with_seed(s)))[1:] for s in (41, 42, 43)]
    train, val = runs[:2], runs[2:]
    a = selection.select_structure(train, val, DEFAULT_MODEL, budget=3)
    b = selection.select_structure(train, val, DEFAULT_MODEL, budget=3)
    assert a.config == b.config and [c.mae for c in a.candidates] == [c.mae for c in b.candidates]
    assert len(a.candidates) <= 3
    norm = np.asarray(a.start_tail)
    assert np.sum(np.asarray(a.tail) / norm) <= 3.0 + 1e-12


def test_the_search_keeps_what_lowers_the_filtered_errors_tail():
    """The choice is judged on the 99th percentile of the eq. 8 filtered free-running error
    (where thresholds are set), cross-validated, not on the MAE, which is reported beside it;
    a move is kept only when it gains more than the score's noise (KEEP_MARGIN)."""
    sc = dataclasses.replace(load_scenario("healthy"), samples=2500)
    runs = [io_arrays(simulate(sc.with_seed(s)))[1:] for s in (41, 42, 43)]
    train, val = runs[:2], runs[2:]
    sel = selection.select_structure(train, val, DEFAULT_MODEL, budget=6, filter_x=0.9)
    norm = np.asarray(sel.start_tail)
    best = 3.0
    for c in sel.candidates:
        assert c.score == pytest.approx(float(np.sum(np.asarray(c.tail) / norm)), rel=1e-12)
        assert c.kept == (c.score < best - selection.KEEP_MARGIN)
        best = c.score if c.kept else best
    folds = ((train + val)[0::2], (train + val)[1::2])
    mae, tail = selection.cross_validated_errors(sel.config, folds, 150, 0.9)
    assert (mae, tail) == (sel.mae, sel.tail)
    # the tail is after the detector's filter: another filter gives another tail
    assert selection.cross_validated_errors(sel.config, folds, 150, 0.5)[1] != tail
    # the model returned is the chosen structure fitted on the training runs
    assert sel.model.config == sel.config
    assert selection.free_run_errors(sel.model, val, 150, 0.9)[1] != tail


def test_every_run_is_judged_by_a_model_that_did_not_learn_it():
    """Two-fold cross-validation: each fold's runs are judged by the model of the other fold."""
    from diagd.diagnosis.model import EngineModel

    sc = dataclasses.replace(load_scenario("healthy"), samples=2500)
    r = [io_arrays(simulate(sc.with_seed(s)))[1:] for s in (41, 42, 43, 44)]
    a, b = [r[0], r[2]], [r[1], r[3]]

    def fit(runs):
        return EngineModel(DEFAULT_MODEL).fit([u for u, _ in runs], [y for _, y in runs])

    ma, mb = fit(a), fit(b)
    errs = [ma.scaling_.y(y) - ma.simulate(u, y[0]) for u, y in b]
    errs += [mb.scaling_.y(y) - mb.simulate(u, y[0]) for u, y in a]
    want = selection._errors(errs, 150, 0.9)
    assert selection.cross_validated_errors(DEFAULT_MODEL, (a, b), 150, 0.9) == want
    # judged in-sample instead, the same runs give another (smaller) error
    own = [m.scaling_.y(y) - m.simulate(u, y[0]) for m, runs in ((ma, a), (mb, b)) for u, y in runs]
    assert selection._errors(own, 150, 0.9) != want


def test_coverage_gaps_name_the_missing_range():
    sc = load_scenario("healthy")
    low = simulate(dataclasses.replace(sc, samples=1500, throttle_deg=(20.0, 30.0)))
    wide = simulate(dataclasses.replace(sc, samples=1500, throttle_deg=(20.0, 60.0)))
    gaps = coverage_gaps([low], [wide])
    assert gaps and any(g.startswith("throttle") for g in gaps)
    assert coverage_gaps([wide], [wide]) == []


def test_a_sensor_fault_reading_high_is_not_a_range_the_engine_visits():
    sc = load_scenario("healthy")
    h = simulate(dataclasses.replace(sc, samples=3000))
    f = simulate(dataclasses.replace(sc, samples=3000))  # the same drive ...
    f.speed_rpm[1000:1600] *= 1.3  # ... with the speed sensor reading 30 % high
    assert any(g.startswith("speed") for g in coverage_gaps([h], [f]))
    clean = np.ones(len(f.speed_rpm), dtype=bool)
    clean[1000:1600] = False  # the fault-free samples, as train takes them from the truth
    assert not any(g.startswith("speed") for g in coverage_gaps([h], [f], masks=[clean]))


@pytest.fixture(scope="module")
def short_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("short")
    record(load_scenario("healthy").with_seed(7), d / "h.log")
    return d


def test_two_minutes_of_healthy_driving_is_refused_in_one_line(short_logs, tmp_path):
    r = subprocess.run(
        [BIN / "diagd", "train", "--healthy", short_logs / "h.log", "--out", tmp_path / "m",
         "--budget", "0"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.startswith("diagd: error: too little healthy driving")
    assert "more minutes of healthy driving" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "m.npz").exists()


def test_force_trains_anyway_and_keeps_the_warning(short_logs, tmp_path):
    r = subprocess.run(
        [BIN / "diagd", "train", "--healthy", short_logs / "h.log", "--out", tmp_path / "m",
         "--budget", "0", "--force"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "diagd: warning: too little healthy driving" in r.stderr
    meta = json.loads((tmp_path / "m.json").read_text())
    assert any("too little healthy driving" in w for w in meta["info"]["warnings"])


def test_diagd_prints_the_stored_warning_at_start(short_logs, tmp_path):
    m = tmp_path / "m"
    r = subprocess.run(
        [BIN / "diagd", "train", "--healthy", short_logs / "h.log", "--out", m, "--budget", "0",
         "--force"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rep = subprocess.run(
        [BIN / "diagd", "replay", short_logs / "h.log", "--model", f"{m}.npz"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert "diagd: warning: the model file says: too little healthy driving" in rep.stderr
