"""Ambient pressure and temperature: a model trained with the ambient known holds at another
altitude and on a hotter day.

The manifold pressure is referred to the training ambient (p0 + (p - p0) ref / p_a, p0 the
zero-flow pressure of the speed-density port flow, times (T_ref / T_a) ** x), the manifold
temperature in kelvin by T_ref / T_a, and the speed channel reads the fuel and its own past
only; see diagd.diagnosis.ambient.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diagd.diagnosis.ambient import (
    AmbientCompensation,
    AmbientError,
    ambient_per_sample,
    zero_flow_pressure,
)
from diagd.diagnosis.model import ModelConfig, regressor_layout
from diagd.diagnosis.modelfile import ModelFileError
from diagd.diagnosis.pipeline import Diagnoser
from diagd.diagnosis.train import AMBIENT_MODEL, DEFAULT_MODEL, train_diagnoser
from diagd.schema import AmbientSample, Sample
from virtual_ecu.mvem import SET_A
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

BIN = Path(sys.executable).parent
HEALTHY = load_scenario("healthy")


def test_the_pressure_is_referred_to_the_training_ambient():
    c = AmbientCompensation(100.0, 10.0)
    assert c.map_kpa(55.0, 80.0) == pytest.approx(10.0 + 45.0 * 100.0 / 80.0)
    assert c.map_kpa(55.0, 100.0) == pytest.approx(55.0)
    out = c.map_kpa(np.array([55.0, 55.0]), np.array([80.0, np.nan]))
    assert out[0] == pytest.approx(66.25) and out[1] == 55.0  # no ambient: as it is
    assert c.gain(80.0) == pytest.approx(1.25) and c.gain(math.nan) == 1.0
    for bad in ((120.0, 10.0), (100.0, -1.0), (100.0, 60.0)):
        with pytest.raises(ValueError, match="ambient"):
            AmbientCompensation(*bad)


def test_the_commands_range_is_the_librarys():
    from diagd.cli import options
    from diagd.diagnosis.ambient import AMBIENT_KPA_RANGE

    assert options._AMBIENT_KPA == AMBIENT_KPA_RANGE  # kept apart so --help imports no numpy


def referred_map_kpa(c, arrays, p, ambient_kpa=None):
    return c.map_kpa(p, ambient_per_sample(arrays, len(p), ambient_kpa))


def test_a_runs_own_ambient_comes_first_then_the_fixed_one():
    c = AmbientCompensation(100.0, 0.0)
    p = np.full(3, 50.0)
    own = {"ambient_kpa": np.array([80.0, np.nan, 100.0])}
    assert referred_map_kpa(c, own, p).tolist() == [62.5, 50.0, 50.0]
    assert referred_map_kpa(c, own, p, 50.0).tolist() == [62.5, 100.0, 50.0]
    assert referred_map_kpa(c, {}, p, 80.0).tolist() == [62.5] * 3
    assert referred_map_kpa(c, {"ambient_kpa": 80.0}, p).tolist() == [62.5] * 3
    # a decoded 0, a negative value or one no road has (a raw 0xFFFF x 0.01 = 655 kPa) is no
    # ambient: the run's fixed one, in step as in run
    bad = {"ambient_kpa": np.array([0.0, -5.0, np.inf])}
    assert referred_map_kpa(c, {"ambient_kpa": np.array([655.35, 30.0, 80.0])}, p).tolist() == [
        50.0,
        50.0,
        62.5,
    ]
    assert referred_map_kpa(c, bad, p, 80.0).tolist() == [62.5] * 3
    assert referred_map_kpa(c, bad, p).tolist() == [50.0] * 3
    with pytest.raises(ValueError, match="ambient_kpa: 2 values for 3 samples"):
        referred_map_kpa(c, {"ambient_kpa": [1.0, 2.0]}, p)


def test_the_zero_flow_pressure_is_the_engines_residual_gas_offset():
    r = simulate(HEALTHY.with_seed(5))
    p0 = zero_flow_pressure(r.map_kpa, r.mat_degc, r.speed_rpm, r.fuel_gps)
    assert p0 == pytest.approx(100.0 * SET_A.y_i_bar / SET_A.s_i, abs=0.5)  # 8.33 kPa
    with pytest.raises(AmbientError, match="no fuel command"):
        zero_flow_pressure(r.map_kpa, r.mat_degc, r.speed_rpm, 0.0 * r.fuel_gps)
    with pytest.raises(AmbientError, match="too little manifold pressure"):
        zero_flow_pressure(0.0 * r.map_kpa + 50.0, r.mat_degc, r.speed_rpm, r.fuel_gps)


def test_which_inputs_and_outputs_a_channel_reads():
    terms, cols, _, _ = regressor_layout(AMBIENT_MODEL)
    speed = {terms[n][:2] for n in cols[0]}
    assert speed == {("u", 1), ("y", 0)}  # the fuel and its own past only
    assert {terms[n][:2] for n in cols[1]} >= {("u", 0), ("u", 1), ("y", 1)}
    d = AMBIENT_MODEL.to_dict()
    assert ModelConfig.from_dict(d) == AMBIENT_MODEL
    # a structure reading everything writes neither key (the shipped files stay as they are)
    assert "u_inputs" not in DEFAULT_MODEL.to_dict() and "y_channels" not in DEFAULT_MODEL.to_dict()
    with pytest.raises(ValueError, match="u signal indices"):
        regressor_layout(dataclasses.replace(DEFAULT_MODEL, u_inputs=((2,), (0,), (0,))))


REF_DEGC = SET_A.t_a_k - 273.15  # Set A's ambient, 23.85 degC


@pytest.fixture(scope="module")
def compensated():
    """Trained on sea-level driving at Set A's ambient temperature only, with its ambient
    (101.3 kPa, 23.85 degC) given."""
    healthy = [simulate(HEALTHY.with_seed(s)) for s in (61, 62, 63)]
    diag, rep = train_diagnoser(healthy, ambient_kpa=101.3, ambient_degc=REF_DEGC)
    assert diag.model.config.u_inputs == AMBIENT_MODEL.u_inputs
    assert any(
        n.startswith("ambient: manifold pressure and temperature referred to 101.3 kPa, 23.9 degC")
        for n in rep.notes
    )
    return diag


@pytest.fixture(scope="module")
def high():
    """Healthy driving held at 84.5 kPa, about 1,500 m."""
    return simulate(dataclasses.replace(HEALTHY.with_seed(64), ambient_kpa=(84.5, 84.5)))


def _known_and_not(diag, run, **unknown):
    """Verdicts with the run's ambient and with ``unknown`` fields set to None, and the mean
    residuals of each over the samples not warming up in the first."""
    known = diag.run(run)
    not_known = diag.run(dataclasses.replace(run, **unknown))
    ok = ~known.warming_up
    means = (np.mean(v.residuals[ok], axis=0) for v in (known, not_known))
    return known, not_known, *means


def test_at_1500_m_the_residuals_stay_near_zero_only_when_the_ambient_is_known(compensated, high):
    known, unknown, e_known, e_unknown = _known_and_not(compensated, high, ambient_kpa=None)
    # the pressure reads 17 % low without the ambient: far beyond its threshold
    assert e_unknown[1] < -compensated.detector.lo[1]
    assert abs(e_known[1]) < 0.2 * abs(e_unknown[1])
    # the speed channel does not read the throttle, so it follows the thinner air's torque
    assert abs(e_known[0]) < 0.3 * compensated.detector.hi[0]
    assert known.detected.mean() < 0.2 * unknown.detected.mean()


def test_step_refers_the_pressure_as_run_does(compensated, high):
    n = 400
    fields = ("time_s", "map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")
    part = {f: getattr(high, f)[:n] for f in fields}
    batch = compensated.run({**part, "ambient_kpa": np.full(n, 84.5)})
    for fixed in (True, False):
        compensated.reset()
        compensated.set_ambient(84.5 if fixed else None)
        res = []
        for k in range(n):
            s = Sample(part["time_s"][k], k % 16, *(part[f][k] for f in fields[1:]))
            if not fixed:  # the sample's own ambient instead
                s = _WithAmbient(s, 84.5)
            res.append(compensated.step(s).residuals)
        assert np.abs(np.asarray(res) - batch.residuals).max() < 1e-12
    compensated.set_ambient(None)
    with pytest.raises(ValueError, match="ambient pressure must be 50 to 110 kPa"):
        compensated.set_ambient(30.0)


class _WithAmbient:
    def __init__(self, s, a):
        self._s, self.ambient_kpa = s, a

    def __getattr__(self, k):
        return getattr(self._s, k)


def test_the_model_file_keeps_the_compensation(compensated, high, tmp_path):
    path = compensated.save(tmp_path / "m.npz")
    back = Diagnoser.from_file(path)
    assert back.ambient == compensated.ambient
    assert back.model.config == compensated.model.config
    a, b = back.run(high), compensated.run(high)
    assert np.array_equal(a.residuals, b.residuals)
    js = tmp_path / "m.json"
    for key, val, where in (
        (
            "ambient",
            {"ref_kpa": 200.0, "map_zero_kpa": 8.0, "range_hold_s": 2.0},
            "ambient.ref_kpa",
        ),
        ("ambient", {"ref_kpa": 100.0, "range_hold_s": 2.0}, "ambient.map_zero_kpa: missing"),
        ("ambient", {"ref_kpa": 100.0, "map_zero_kpa": 8.0, "range_hold_s": -1}, "range_hold_s"),
        ("model", None, "model.u_inputs[0]"),
    ):
        meta = json.loads(js.read_text())
        if key == "model":
            meta["model"]["u_inputs"] = [[5], [0], [0, 1]]
        else:
            meta[key] = val
        meta.pop("json_sha256")
        from diagd.diagnosis.modelfile import json_sha256

        meta["json_sha256"] = json_sha256(meta)
        js.write_text(json.dumps(meta))
        with pytest.raises(ModelFileError, match=where.replace("[", r"\[").replace("]", r"\]")):
            Diagnoser.from_file(path)


def test_the_paper_preset_has_no_compensation():
    with pytest.raises(ValueError, match="paper preset"):
        train_diagnoser([simulate(HEALTHY.with_seed(65))], preset="paper", ambient_kpa=101.3)


def _diagd(*args, timeout=300):
    return subprocess.run(
        [BIN / "diagd", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def _detected(trace: Path) -> int:
    import csv

    with trace.open(newline="") as f:
        return sum(int(r["detected"]) for r in csv.DictReader(f))


@pytest.mark.slow  # end to end: logs recorded, trained and replayed by the commands
def test_the_commands_take_the_ambient(tmp_path):
    record(HEALTHY.with_seed(66), tmp_path / "h.log", tmp_path / "h.csv")
    r = _diagd("train", "--healthy", tmp_path / "h.log", "--out", tmp_path / "m", "--budget", 0,
               "--force", "--ambient-kpa", 101.3)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "note: trained for other altitudes" in r.stdout
    assert json.loads((tmp_path / "m.json").read_text())["ambient"]["ref_kpa"] == 101.3
    ev = ("evaluate", tmp_path / "h.log", "--truth", tmp_path / "h.csv")
    r = _diagd(*ev, "--model", tmp_path / "m.npz")
    assert r.returncode == 0 and "none given (--ambient-kpa)" in r.stderr, r.stderr
    r = _diagd(*ev, "--model", tmp_path / "m.npz", "--ambient-kpa", 101.3)
    assert r.returncode == 0 and "note" not in r.stderr, r.stderr
    r = _diagd(*ev, "--ambient-kpa", 84.5)  # the shipped model: not trained for it
    assert r.returncode == 0 and "--ambient-kpa 84.5 ignored" in r.stderr, r.stderr
    r = _diagd(*ev, "--ambient-kpa", 250)
    assert r.returncode == 2 and "an ambient pressure is 50 to 110 kPa" in r.stderr, r.stderr
    # replay (bulk and frame by frame) and the daemon take it the same way
    for extra in ((), ("--stream",)):
        tr = tmp_path / "t.csv"
        rep = ("replay", tmp_path / "h.log", "--model", tmp_path / "m.npz", "--trace", tr, *extra)
        r = _diagd(*rep)
        assert r.returncode == 0 and "none given (--ambient-kpa)" in r.stderr, r.stderr
        r = _diagd(*rep, "--ambient-kpa", 101.3)
        assert r.returncode == 0 and "note" not in r.stderr, r.stderr
        at_sea = _detected(tr)
        # a sea-level log said to be at 84.5 kPa: its pressure referred 20 % up, detected
        assert _diagd(*rep, "--ambient-kpa", 84.5).returncode == 0
        assert _detected(tr) > 0.5 * 6000 > 10 * at_sea
    r = _diagd("--interface", "virtual", "--channel", "amb", "--duration", 1, "--ambient-kpa", 40)
    assert r.returncode == 2 and "an ambient pressure is 50 to 110 kPa" in r.stderr, r.stderr


def test_sample_arrays_keep_the_ambient_where_a_part_has_it():
    from diagd.can.arrays import SampleArrays
    from diagd.schema import AmbientSample

    s = Sample(0.0, 0, 50.0, 20.0, 3000.0, 30.0, 1.0)
    a = SampleArrays.from_samples([s, s])
    b = SampleArrays.from_samples([AmbientSample(*(getattr(s, f) for f in s.__slots__), 84.5)])
    assert a.ambient_kpa is None and b.ambient_kpa.tolist() == [84.5]
    both = SampleArrays.concatenate([a, b])
    assert np.isnan(both.ambient_kpa[:2]).all() and both.ambient_kpa[2] == 84.5
    assert (
        both.sample(2).ambient_kpa == 84.5 and SampleArrays.concatenate([a, a]).ambient_kpa is None
    )


@pytest.mark.slow  # end to end: logs recorded, trained and replayed by the commands
def test_a_vehicle_map_carries_the_ambient_from_training_to_diagnosis(tmp_path):
    """The example vehicle's map with ambient_kpa = Ambient.BaroPress: train takes its reference
    from the healthy logs, and a run at 1,500 m is referred by the ambient it logs."""
    from diagd.can.signalmap import load_signal_map
    from diagd.cli.evaluate import load_log
    from virtual_ecu.vehicle import VehicleEncoder, load_vehicle

    veh = Path(__file__).resolve().parents[2] / "docs" / "examples" / "vehicle"
    dbc = veh / "vehicle.dbc"
    text = (veh / "vehicle.signals.toml").read_text()
    text = text.replace(
        "[messages.EngineStatus]",
        'ambient_kpa = { message = "Ambient", signal = "BaroPress" }\n'
        'ambient_degc = { message = "Ambient", signal = "AmbientTemp" }\n\n'
        "[messages.EngineStatus]",
    )
    smap_path = tmp_path / "veh.toml"
    smap_path.write_text(text)
    assert {"ambient_kpa", "ambient_degc"} <= set(load_signal_map(smap_path).roles)
    enc = VehicleEncoder(*load_vehicle(smap_path, dbc))
    logs = []
    for s in (71, 72, 73):
        logs.append(tmp_path / f"h{s}.log")
        record(HEALTHY.with_seed(s), logs[-1], vehicle=enc)
    r = _diagd("train", "--signals", smap_path, "--dbc", dbc, "--healthy", *logs,
               "--out", tmp_path / "m", "--budget", 0, "--force")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "trained for other altitudes: the manifold pressure is referred to 101.3" in r.stdout
    # AmbientTemp is whole degrees: the logs' median of 23.85 degC
    assert "the manifold temperature is referred to 24.0 degC" in r.stdout
    high = dataclasses.replace(HEALTHY.with_seed(74), ambient_kpa=(84.5, 84.5))
    record(high, tmp_path / "high.log", vehicle=enc)
    diag = Diagnoser.from_file(tmp_path / "m.npz", dbc_path=dbc)
    arrays, _ = load_log([tmp_path / "high.log"], dbc, diag.signals)
    assert np.nanmedian(arrays.ambient_kpa) == pytest.approx(84.5, abs=0.01)
    known = diag.run(arrays)
    unknown = diag.run(dataclasses.replace(arrays, ambient_kpa=None))
    # the measured pressure referred by the logged ambient; the model, independent of the
    # measurements, predicts the same once its start (from the first, referred, sample) has
    # faded; how well the referred pressure then matches the prediction depends on the model
    # (docs/method.md, ambient pressure)
    half = slice(len(arrays) // 2, None)
    assert np.allclose(known.predicted[half], unknown.predicted[half], atol=1e-9)
    shift = diag.ambient.map_kpa(arrays.map_kpa, arrays.ambient_kpa) - arrays.map_kpa
    gained = (known.residuals - unknown.residuals)[half, 1] * diag.model.scaling_.y_span[1]
    assert gained.mean() == pytest.approx(shift[half].mean(), rel=0.02)
    # and a hot day's manifold temperature by the temperature it logs
    hot = dataclasses.replace(HEALTHY.with_seed(75), ambient_degc=(35.0, 35.0))
    record(hot, tmp_path / "hot.log", vehicle=enc)
    arrays, _ = load_log([tmp_path / "hot.log"], dbc, diag.signals)
    assert np.nanmedian(arrays.ambient_degc) == 35.0
    known = diag.run(arrays)
    unknown = diag.run(dataclasses.replace(arrays, ambient_degc=None))
    cooled = diag.ambient.mat_degc(arrays.mat_degc, arrays.ambient_degc) - arrays.mat_degc
    gained = (known.residuals - unknown.residuals)[half, 2] * diag.model.scaling_.y_span[2]
    assert cooled[half].mean() < -10.0  # 11 K warmer ambient, referred
    assert gained.mean() == pytest.approx(cooled[half].mean(), rel=0.02)
    assert shift.mean() > 8.0  # kPa: 17 % of a ~50 kPa manifold pressure
    # sample by sample (the daemon, a vehicle log's replay) as in the batch
    diag.reset()
    stepped = [diag.step(arrays.sample(k)).residuals for k in range(300)]
    assert np.abs(np.asarray(stepped) - known.residuals[:300]).max() < 1e-12


def test_the_range_hold_counts_as_step_does():
    from diagd.diagnosis.ambient import input_guard

    rng = np.random.default_rng(3)
    for _ in range(200):
        n, hold, left0 = int(rng.integers(0, 40)), int(rng.integers(1, 8)), int(rng.integers(0, 8))
        out = rng.random(n) < rng.choice([0.0, 0.05, 0.3])
        left, want = left0, []
        for o in out:  # Diagnoser._held
            left = hold if o else left
            want.append(left > 0)
            left = max(left - 1, 0)
        held, after = input_guard(out, hold, left0)
        assert held.tolist() == want and after == left


def test_the_range_hold_is_the_same_in_every_path(compensated, high):
    """Held verdicts where an input leaves its trained range (at 1,500 m the fuel at low
    throttle is below any at sea level): batch, numpy step, compiled step and a batch in chunks
    agree, across a gap bridged, a gap that restarts the model and a restart given."""
    n = 3000
    fields = ("time_s", "map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")
    part = {f: np.array(getattr(high, f)[:n], dtype=float) for f in fields}
    part["ambient_kpa"] = np.full(n, 84.5)
    keep = np.ones(n, dtype=bool)
    keep[1000:1003] = False  # bridged
    keep[2000:2040] = False  # too long: the model restarts
    part = {k: v[keep] for k, v in part.items()}
    m = int(keep.sum())
    d = compensated
    assert d.range_hold_samples == 100
    full = d.run(part, restarts=[1500])
    held = full.warming_up[d.warmup_samples :]
    assert 0 < held.sum() < len(held)  # the hold acts, and not everywhere
    chunks = []
    for a, b in ((0, 700), (700, 1234), (1234, m)):
        sub = {k: v[a:b] for k, v in part.items()}
        chunks.append(d.run(sub, restarts=[1500 - a] if a <= 1500 < b else None, resume=True))
    assert np.array_equal(np.concatenate([c.warming_up for c in chunks]), full.warming_up)
    assert np.array_equal(np.concatenate([c.detected for c in chunks]), full.detected)
    for compiled in (False, True):
        d.reset()
        d.use_compiled(compiled)
        vs = []
        for k in range(m):
            if k == 1500:
                d.reset()
            s = _WithAmbient(
                Sample(part["time_s"][k], k % 16, *(part[f][k] for f in fields[1:])), 84.5
            )
            vs.append(d.step(s))
        assert [v.warming_up for v in vs] == full.warming_up.tolist(), compiled
        assert [v.detected for v in vs] == full.detected.tolist(), compiled
    d.use_compiled(None)
    d.reset()


@pytest.mark.slow
def test_a_healthy_climb_to_1500_m_confirms_no_dtc_when_the_ambient_is_known():
    """The shipped model's training data (sea level), trained with the ambient known: a
    20-minute healthy climb from 101.3 to 84.5 kPa confirms no DTC with the ambient given,
    and the air leak without it (as the shipped model does)."""
    from diagd import build_default_model as b
    from diagd.dtc.manager import DtcManager

    healthy = [simulate(HEALTHY.with_seed(s)) for s in b.HEALTHY_SEEDS]
    validation = [simulate(HEALTHY.with_seed(s)) for s in b.VALIDATION_SEEDS]
    faults = [simulate(sc) for sc in b.fault_training_scenarios()]
    diag, _ = train_diagnoser(
        healthy, [(r, r.fault) for r in faults], validation=validation, ambient_kpa=101.3
    )
    climb = simulate(
        dataclasses.replace(HEALTHY, seed=77, samples=60000, ambient_kpa=(101.3, 84.5))
    )

    def confirmed(run):
        v = diag.run(run)
        dtc = DtcManager()
        for k in range(len(run)):
            dtc.update(v.verdict(k))
        return sorted(x.code for x in dtc.records() if x.status & 0x08)

    assert confirmed(climb) == []
    assert "P2279" in confirmed(dataclasses.replace(climb, ambient_kpa=None))


# -- ambient temperature ---------------------------------------------------------------------


def test_the_temperature_is_referred_in_kelvin_and_shares_in_the_pressure():
    c = AmbientCompensation(None, 10.0, ref_degc=20.0)  # temperature only
    ratio = (20.0 + 273.15) / (0.0 + 273.15)
    assert c.mat_degc(30.0, 0.0) == pytest.approx((30.0 + 273.15) * ratio - 273.15)
    x = c.map_temperature_exponent
    assert 0.3 <= x <= 0.5  # between the throttle's choked 0.5 and below (ambient.py)
    assert c.map_kpa(55.0, math.nan, 0.0) == pytest.approx(10.0 + 45.0 * ratio**x)
    assert c.map_kpa(55.0, 80.0, math.nan) == 55.0  # trained without the pressure: not used
    assert c.refer(55.0, 80.0, 0.0) == pytest.approx(c.map_kpa(55.0, 80.0, 0.0), rel=1e-15)
    assert c.refer_mat(30.0, 0.0) == pytest.approx(c.mat_degc(30.0, 0.0), rel=1e-15)
    out = c.mat_degc(np.array([30.0, 30.0]), np.array([0.0, np.nan]))
    assert out[1] == 30.0 and c.refer_mat(30.0, None) == 30.0  # not known: as it is
    both = AmbientCompensation(100.0, 10.0, ref_degc=20.0, map_temperature_exponent=1.0)
    assert both.gain(80.0, 0.0) == pytest.approx(1.25 * ratio)
    # a model trained without the temperature is as it was: the pressure part only
    p_only = AmbientCompensation(100.0, 10.0)
    assert p_only.gain(80.0, 0.0) == 1.25 and p_only.mat_degc(30.0, 0.0) == 30.0
    assert list(p_only.to_dict()) == ["ref_kpa", "map_zero_kpa", "range_hold_s"]  # files as before
    assert AmbientCompensation.from_dict(c.to_dict()) == c
    assert AmbientCompensation.from_dict(both.to_dict()) == both
    for kw in (
        {"ref_kpa": None},
        {"ref_degc": 80.0},
        {"ref_degc": 20.0, "map_temperature_exponent": 2.0},
    ):
        with pytest.raises(ValueError, match="ambient"):
            AmbientCompensation(**{"ref_kpa": 100.0, "map_zero_kpa": 10.0, **kw})


def test_the_range_hold_counts_a_temperature_away_from_the_training_one():
    from diagd.diagnosis.ambient import off_reference

    c = AmbientCompensation(101.3, 8.0, ref_degc=20.0)
    assert off_reference(c, 101.3, 26.0) and not off_reference(c, 101.3, 24.0)
    assert off_reference(c, 90.0, 20.0) and not off_reference(c, None, None)
    assert off_reference(c, np.array([101.3, 101.3]), np.array([10.0, np.nan])).tolist() == [
        True,
        False,
    ]
    assert not off_reference(AmbientCompensation(101.3, 8.0), 101.3, 0.0)  # trained without it


@pytest.fixture(scope="module")
def hot():
    """Healthy driving at sea level on a 35 degC day (Set A's own is 23.85)."""
    return simulate(dataclasses.replace(HEALTHY.with_seed(67), ambient_degc=(35.0, 35.0)))


def test_on_a_hot_day_the_temperature_residual_stays_near_zero_when_known(compensated, hot):
    known, unknown, e_known, e_unknown = _known_and_not(compensated, hot, ambient_degc=None)
    # 11 K warmer air reads as a manifold temperature far beyond its threshold
    assert e_unknown[2] > 2 * compensated.detector.hi[2]
    assert abs(e_known[2]) < 0.05 * e_unknown[2]
    assert abs(e_known[1]) < 0.5 * compensated.detector.lo[1]
    assert known.detected.mean() < 0.05 < 0.9 < unknown.detected.mean()


def test_step_refers_the_temperature_as_run_does(compensated, hot):
    n = 400
    fields = ("time_s", "map_kpa", "mat_degc", "speed_rpm", "throttle_deg", "fuel_gps")
    part = {f: getattr(hot, f)[:n] for f in fields}
    amb = {"ambient_kpa": np.full(n, 90.0), "ambient_degc": np.full(n, 35.0)}
    batch = compensated.run({**part, **amb})
    for fixed in (True, False):
        compensated.reset()
        compensated.set_ambient(*((90.0, 35.0) if fixed else (None, None)))
        res = []
        for k in range(n):
            s = Sample(part["time_s"][k], k % 16, *(part[f][k] for f in fields[1:]))
            if not fixed:  # the sample's own ambient instead
                s = AmbientSample(*(getattr(s, f) for f in s.__slots__), 90.0, 35.0)
            res.append(compensated.step(s).residuals)
        assert np.abs(np.asarray(res) - batch.residuals).max() < 1e-12
    # an implausible temperature of its own (a raw 0xFF of AmbientTemp: 215 degC) is no
    # ambient: step and run both take the run's fixed one instead, or none
    compensated.set_ambient(90.0, 35.0)
    junk = compensated.run({**part, **amb, "ambient_degc": np.full(n, 215.0)})
    assert np.array_equal(junk.residuals, compensated.run({**part, **amb}).residuals)
    compensated.reset()
    s = dataclasses.replace(s, ambient_kpa=90.0, ambient_degc=215.0)
    assert compensated._ambient_of(s) == (90.0, 35.0)
    from diagd.diagnosis.ambient import AMBIENT_DEGC_RANGE, plausible

    assert not any(plausible(v, AMBIENT_DEGC_RANGE) for v in (None, "warm", math.nan, 215.0))
    assert plausible(-5.0, AMBIENT_DEGC_RANGE)
    compensated.set_ambient(None)
    with pytest.raises(ValueError, match="ambient temperature must be -50 to 60 degC"):
        compensated.set_ambient(None, 75.0)


def test_the_model_file_keeps_the_temperature(compensated, hot, tmp_path):
    path = compensated.save(tmp_path / "m.npz")
    back = Diagnoser.from_file(path)
    assert back.ambient == compensated.ambient and back.ambient.ref_degc == REF_DEGC
    assert np.array_equal(back.run(hot).residuals, compensated.run(hot).residuals)
    from diagd.diagnosis.modelfile import json_sha256

    js = tmp_path / "m.json"
    good = json.loads(js.read_text())["ambient"]
    for change, where in (
        ({"ref_degc": 99.0}, "ambient.ref_degc"),
        ({"map_temperature_exponent": 3.0}, "ambient.map_temperature_exponent"),
        ({"ref_kpa": None, "ref_degc": None}, "ambient: needs ref_kpa, ref_degc or both"),
    ):
        meta = json.loads(js.read_text())
        meta["ambient"] = {k: v for k, v in {**good, **change}.items() if v is not None}
        meta.pop("json_sha256")
        meta["json_sha256"] = json_sha256(meta)
        js.write_text(json.dumps(meta))
        with pytest.raises(ModelFileError, match=where):
            Diagnoser.from_file(path)


def test_sample_arrays_keep_the_ambient_temperature():
    from diagd.can.arrays import SampleArrays

    s = Sample(0.0, 0, 50.0, 20.0, 3000.0, 30.0, 1.0)
    vals = [getattr(s, f) for f in s.__slots__]
    a = SampleArrays.from_samples([AmbientSample(*vals, ambient_degc=35.0)])
    assert np.isnan(a.ambient_kpa[0]) and a.ambient_degc.tolist() == [35.0]
    both = SampleArrays.concatenate([SampleArrays.from_samples([s]), a])
    assert np.isnan(both.ambient_degc[0]) and both.sample(1).ambient_degc == 35.0
    assert math.isnan(both.sample(1).ambient_kpa)


def test_the_commands_name_a_bad_ambient_temperature():
    r = _diagd("evaluate", "x.log", "--ambient-degc", 75)
    assert r.returncode == 2 and "an ambient temperature is -50 to 60 degC" in r.stderr, r.stderr
    from diagd.cli import options
    from diagd.diagnosis.ambient import AMBIENT_DEGC_RANGE

    assert options._AMBIENT_DEGC == AMBIENT_DEGC_RANGE  # kept apart so --help imports no numpy


def test_use_ambient_says_what_it_ignores_and_assumes():
    from diagd.cli.options import use_ambient

    shipped = Diagnoser.from_file()
    assert "--ambient-degc 35 ignored" in use_ambient(shipped, None, 35.0)
    p_only = Diagnoser.from_file()
    p_only.ambient = AmbientCompensation(101.3, 8.0)
    note = use_ambient(p_only, 101.3, 35.0)
    assert note == "--ambient-degc 35 ignored: the model was trained without it"
    t_only = Diagnoser.from_file()
    t_only.ambient = AmbientCompensation(None, 8.0, ref_degc=20.0)
    note = use_ambient(t_only, None, None)
    assert "none given (--ambient-degc): samples without one of their own are taken at the " in note
    assert "training ambient, 20.0 degC" in note
    assert "--ambient-kpa" not in note


def test_train_takes_the_logs_median_of_plausible_ambients_only():
    from types import SimpleNamespace

    from diagd.cli.evaluate import TruthError
    from diagd.cli.train import logged_ambient

    logs = [SimpleNamespace(ambient_degc=np.array([24.0, 215.0, 23.0, np.nan, 24.0])),
            SimpleNamespace(ambient_degc=None)]  # fmt: skip
    assert logged_ambient(logs, "ambient_degc") == 24.0  # 215 is a raw "not available"
    with pytest.raises(
        TruthError, match=r"reads ambient_kpa, but no healthy log has a value in 50"
    ):
        logged_ambient([SimpleNamespace(ambient_kpa=np.array([0.0, 655.35]))], "ambient_kpa")
