"""Slow: the shipped default model on 24 unseen fault scenarios and a 20-minute fault-free run.

Same code as `python bench/generalisation.py`; asserts the issue-3 targets the model meets.
"""

import pytest

pytest.importorskip("virtual_ecu.simulate")


@pytest.mark.slow
def test_default_model_generalises_to_unseen_scenarios(bench):
    from diagd.diagnosis.pipeline import Diagnoser

    g = bench("generalisation")
    res = g.evaluate(Diagnoser.from_file())
    assert res["scenarios"] >= 20
    assert res["tdr_ge_0.10"] >= 0.95, res["tdr_ge_0.10"]
    assert res["isolation_ge_0.10"] >= 0.90, res["isolation_ge_0.10"]
    assert res["far_samples"] >= 59000 and res["far_20min"] <= 0.001, res["far_20min"]
    assert res["median_delay_s"] <= 0.5, res["median_delay_s"]
    # every event with m >= 0.10 is detected
    assert not [e for e in res["missed_events"] if e["magnitude"] >= 0.1 - 1e-9]
