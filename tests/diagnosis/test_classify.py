"""Fault classifier: the paper's target matrix, separation of fault signatures, isolation rule."""

import numpy as np
import pytest

from diagd.diagnosis.classify import FaultClassifier, isolate, target_matrix
from diagd.schema import FAULTS, NO_FAULT


def paper_labels():
    """The paper's fault run labels (Figure 10 windows, 1-based 3001-3300 ... 5401-5700)."""
    lab = np.full(6000, NO_FAULT, dtype=object)
    for f, a in zip(FAULTS, (3000, 3600, 4200, 4800, 5400), strict=True):
        lab[a : a + 300] = f
    return lab


def test_target_matrix_is_figure_10():
    T = target_matrix(paper_labels())
    assert T.shape == (6000, 5)
    assert T[:3000].sum() == 0 and T[3300:3600].sum() == 0 and T[5700:].sum() == 0
    for j, a in enumerate((3000, 3600, 4200, 4800, 5400)):
        assert (T[a : a + 300, j] == 1).all() and T[a : a + 300].sum() == 300
    with pytest.raises(ValueError, match="unknown fault labels"):
        target_matrix(["none", "flat_tyre"])


def _signatures(n_per=300, seed=0):
    """Residual triples like the engine's: each fault moves its own direction."""
    rng = np.random.default_rng(seed)
    dirs = {
        "speed_sensor": (0.2, 0.0, 0.0),
        "map_sensor": (0.0, 0.2, 0.0),
        "mat_sensor": (0.0, 0.0, 1.0),
        "injector": (-0.1, 0.03, 0.0),
        "air_leak": (-0.02, -0.12, 0.0),
    }
    E, L = [rng.normal(scale=0.005, size=(2000, 3))], [np.full(2000, NO_FAULT, dtype=object)]
    for f, d in dirs.items():
        E.append(
            np.array(d) * rng.uniform(0.6, 1.2, size=(n_per, 1))
            + rng.normal(scale=0.005, size=(n_per, 3))
        )
        L.append(np.full(n_per, f, dtype=object))
    return np.vstack(E), np.concatenate(L)


@pytest.mark.parametrize("solver,scale", [("rls", None), ("batch", (0.03, 0.03, 0.1))])
def test_classifier_isolates_separated_signatures(solver, scale):
    E, L = _signatures()
    clf = FaultClassifier(n_centres=50, mu=1.0, delta=1e5, solver=solver, input_scale=scale).fit(
        E, L
    )
    Et, Lt = _signatures(seed=1)
    out = clf.predict_raw(Et)
    faulty = Lt != NO_FAULT
    fault, conf = isolate(out, faulty, 0.5)
    assert (fault[faulty] == Lt[faulty]).mean() > 0.95
    one = np.array([clf.predict_one_raw(e) for e in Et[:50]])
    np.testing.assert_allclose(one, out[:50], atol=1e-12)


def test_isolate_needs_detection_and_the_threshold():
    out = np.array(
        [[0.9, 0.1, 0, 0, 0], [0.4, 0.3, 0, 0, 0], [0.0, 0.0, 0, 0.7, 0], [0.9, 0, 0, 0, 0]]
    )
    fault, conf = isolate(out, np.array([True, True, True, False]), 0.5)
    assert fault.tolist() == ["speed_sensor", NO_FAULT, "injector", NO_FAULT]
    assert conf.tolist() == [0.9, 0.0, 0.7, 0.0]
