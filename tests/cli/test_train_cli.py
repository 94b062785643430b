"""`diagd train` and `diagd evaluate` on real recorded candump logs (virtual-ecu record)."""

import dataclasses
import json

import pytest

from diagd.cli import main

record = pytest.importorskip("virtual_ecu.record").record
load_scenario = pytest.importorskip("virtual_ecu.scenario").load_scenario


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    record(dataclasses.replace(load_scenario("healthy"), samples=4500), d / "healthy.log")
    record(load_scenario("paper"), d / "paper.log", d / "paper.csv")
    return d


def test_train_then_evaluate_paper_preset(logs, capsys):
    out = logs / "paper_model.npz"
    rc = main(
        [
            "train",
            "--healthy",
            str(logs / "healthy.log"),
            "--faults",
            str(logs / "paper.log"),
            "--truth",
            str(logs / "paper.csv"),
            "--preset",
            "paper",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    assert out.is_file() and out.with_suffix(".json").is_file()
    assert "preset paper" in capsys.readouterr().out
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["preset"] == "paper" and meta["detector"]["hi"] == [0.2, 0.1, 0.1]
    assert meta["model"]["n_centres"] == 12 and meta["classifier"]["n_centres"] == 50
    rc = main(
        [
            "evaluate",
            "--log",
            str(logs / "paper.log"),
            "--truth",
            str(logs / "paper.csv"),
            "--model",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["model"]["preset"] == "paper" and len(s["events"]) == 5
    assert len(s["confusion"]["matrix"]) == 5 and all(len(r) == 5 for r in s["confusion"]["matrix"])


def test_evaluate_shipped_model_text_report(logs, capsys):
    rc = main(["evaluate", "--log", str(logs / "paper.log"), "--truth", str(logs / "paper.csv")])
    text = capsys.readouterr().out
    assert rc == 0
    for part in (
        "free-running MAE",
        "true detection rate",
        "false alarm rate",
        "isolation accuracy",
        "confusion matrix",
        "detected after",
    ):
        assert part in text
    assert "MISSED" not in text


def test_load_errors_are_one_line_and_nonzero(logs, tmp_path, capsys):
    rc = main(
        [
            "evaluate",
            "--log",
            str(logs / "paper.log"),
            "--truth",
            str(logs / "paper.csv"),
            "--model",
            str(tmp_path / "missing.npz"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "model file not found" in err
    bad = tmp_path / "bad.csv"
    bad.write_text("sample,time_s,fault,magnitude\n0,0.0,flat_tyre,0.1\n")
    rc = main(["evaluate", "--log", str(logs / "paper.log"), "--truth", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2 and "bad.csv:2: unknown fault" in err and err.count("\n") == 1
    rc = main(["train", "--healthy", str(tmp_path / "nolog.log"), "--out", str(tmp_path / "m.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "nolog.log" in err


def test_train_default_preset_detection_only_without_faults(logs, capsys):
    out = logs / "det_only.npz"
    # one 2-minute log: too short for the tail fit, so --force (and no structure search)
    args = ["train", "--healthy", str(logs / "healthy.log"), "--out", str(out)]
    rc = main([*args, "--budget", "0", "--force"])
    assert rc == 0
    assert "detection only" in capsys.readouterr().out
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["classifier"] is None and meta["preset"] == "default"
