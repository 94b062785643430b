"""When the compiled kernels are loaded: a bulk replay of a long log loads them before its first
round (so that the candump parse uses them too); a parse alone and a streaming replay never do
(LLVM and the object code are about 80 MB of a process that otherwise needs 60)."""

from __future__ import annotations

import dataclasses

import pytest

from diagd.can import candump_blocks
from diagd.can.bulk import read_frames
from diagd.cli import main
from diagd.diagnosis import kernels
from diagd.runtime import bulk_replay

record = pytest.importorskip("virtual_ecu.record").record
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


@pytest.fixture(scope="module")
def long_log(tmp_path_factory):
    """A healthy log just over what makes bulk replay load the kernels up front."""
    path = tmp_path_factory.mktemp("kl") / "long.log"
    sc = dataclasses.replace(load_scenario("healthy"), samples=kernels.BATCH_MIN_SAMPLES + 500)
    record(sc, path)
    assert path.stat().st_size >= kernels.BATCH_MIN_SAMPLES * bulk_replay.BYTES_PER_SAMPLE
    return path


@pytest.fixture
def unloaded(monkeypatch):
    """No kernels loaded for the test (and the loaded ones back after it); counts the compiled
    candump parses."""
    if kernels.disabled():
        pytest.skip("DIAGD_NO_JIT is set")
    saved = (kernels._kernels, kernels._failed, kernels._step, kernels._step_failed)
    kernels.forget()
    calls: list[int] = []
    real = candump_blocks._parse_fixed_compiled

    def counted(*args):
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(candump_blocks, "_parse_fixed_compiled", counted)
    yield calls
    kernels._kernels, kernels._failed, kernels._step, kernels._step_failed = saved


def test_a_parse_alone_and_a_stream_replay_load_no_kernels(long_log, unloaded):
    frames, _ = read_frames(long_log)
    assert len(frames) > 2 * kernels.BATCH_MIN_SAMPLES
    assert main(["replay", str(long_log), "--stream", "-q"]) == 0
    assert kernels.loaded() is None and kernels.failure() is None
    assert unloaded == []  # the numpy route parsed it all


def test_a_bulk_replay_of_a_long_log_parses_with_the_kernels(long_log, unloaded):
    assert main(["replay", str(long_log), "-q"]) == 0
    if kernels.loaded() is None:
        pytest.skip(f"compiled kernels unavailable: {kernels.failure()}")
    assert unloaded  # its first round already took the compiled route
