"""diagd report: figures from a real replayed trace, the confusion counts, and each bad input."""

import contextlib
import io
import subprocess
import sys

import numpy as np
import pytest

from diagd.cli import main
from diagd.cli.report import read_trace
from diagd.schema import FAULTS, NO_FAULT
from diagd.views.plots import confusion_counts
from virtual_ecu.record import record
from virtual_ecu.scenario import FaultSpec, Scenario

pytest.importorskip("matplotlib")

SC = Scenario(
    name="report-test",
    samples=1400,
    seed=11,
    faults=(
        FaultSpec("speed_sensor", 300, 500, 0.2),
        FaultSpec("mat_sensor", 700, 900, 0.2),
        FaultSpec("air_leak", 1100, 1300, 0.2),
    ),
)
FIGURES = ("residuals.png", "residuals_unfiltered.png", "combined.png", "classifier.png")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A recorded run replayed by diagd: bus.log, truth.csv and the trace diagd wrote."""
    d = tmp_path_factory.mktemp("report")
    record(SC, d / "bus.log", d / "truth.csv")
    assert main(["replay", str(d / "bus.log"), "--trace", str(d / "trace.csv"), "-q"]) == 0
    return d


@pytest.fixture(scope="module")
def full_report(run_dir, tmp_path_factory):
    """``diagd report`` with --truth and --log, in-process: (rc, stdout, stderr, out dir)."""
    out = tmp_path_factory.mktemp("figs")
    argv = ["report", str(run_dir / "trace.csv"), "--truth", str(run_dir / "truth.csv")]
    argv += ["--log", str(run_dir / "bus.log"), "--out", str(out)]
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = main(argv)
    return rc, so.getvalue(), se.getvalue(), out


def _rgb(path):
    import matplotlib.image

    img = matplotlib.image.imread(str(path))
    return (img[..., :3] * 255).round().astype(int)


def _has_colour(img, hex_colour, tol=12):
    want = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(img - want).max(-1) <= tol).sum())


def test_full_report_writes_and_lists_every_figure(full_report):
    rc, stdout, stderr, out = full_report
    assert rc == 0, stderr
    # The re-run of the default model on the log reproduced the trace: no warning.
    assert "warning" not in stderr
    for name in (*FIGURES, "confusion.png"):
        p = out / name
        assert str(p) in stdout
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert 10_000 < len(data) < 150_000, (name, len(data))


def test_figures_show_thresholds_and_fault_windows(full_report):
    out = full_report[3]
    res = _rgb(out / "residuals.png")
    # Threshold lines in red, and the three injected windows shaded in their fault colours
    # (alpha-blended on white, so look for the blend, not the pure colour).
    assert _has_colour(res, "#d62728") > 500

    def blend(hex_colour, alpha=0.16):
        c = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])
        b = np.round(255 * (1 - alpha) + c * alpha).astype(int)
        return "#" + "".join(f"{v:02x}" for v in b)

    for colour in ("#1f77b4", "#2ca02c", "#8c564b"):  # speed, MAT, air leak
        assert _has_colour(res, blend(colour), tol=4) > 5000
    # Not shaded: faults that were not injected in this run.
    assert _has_colour(res, blend("#ff7f0e"), tol=2) < 200  # MAP sensor


def test_trace_reader_and_confusion_counts(run_dir):
    from diagd.cli.report import truth_for_trace

    tr = read_trace(run_dir / "trace.csv")
    assert len(tr) == SC.samples
    labels, how = truth_for_trace(tr, run_dir / "truth.csv")
    assert how == "by timestamp"  # record() writes real 20 ms timestamps
    counts = confusion_counts(labels, tr.fault)
    assert counts.shape == (5, 6)
    # Every fault-present sample lands in exactly one cell of its row.
    for i, f in enumerate(FAULTS):
        assert counts[i].sum() == int((labels == f).sum())
    assert counts[FAULTS.index("map_sensor")].sum() == 0
    # Diagonal = samples isolated to their true fault; "none" column = the rest not isolated.
    for f in ("speed_sensor", "mat_sensor", "air_leak"):
        i = FAULTS.index(f)
        assert counts[i, i] == int(((labels == f) & (tr.fault == f)).sum())
        assert counts[i, -1] == int(((labels == f) & (tr.fault == NO_FAULT)).sum())
        assert counts[i, i] > 0.5 * counts[i].sum()  # the default model isolates these


def test_confusion_counts_small_case():
    truth = ["none", "injector", "injector", "air_leak", "air_leak", "air_leak"]
    diag = ["injector", "injector", "none", "air_leak", "injector", "none"]
    c = confusion_counts(truth, diag)
    inj, leak = FAULTS.index("injector"), FAULTS.index("air_leak")
    assert c[inj].tolist() == [0, 0, 0, 1, 0, 1]
    assert c[leak].tolist() == [0, 0, 0, 1, 1, 1]
    assert c.sum() == 5  # the fault-free sample is not counted


def test_trace_only_report(run_dir, tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["report", str(run_dir / "trace.csv"), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    written = sorted(p.name for p in out.iterdir())
    assert written == ["classifier.png", "combined.png", "residuals.png"]
    assert "no --truth" in captured.err


@pytest.mark.parametrize(
    "content, expect",
    [
        (None, "does not exist"),
        ("", "is empty"),
        ("sample,time_s,fault,magnitude\n0,0.0,none,0\n", "missing res_speed"),
        (
            "sample,time_s,res_speed,res_pressure,res_temperature,res_combined,detected,fault,confidence\n"
            "0,0.0,0.1,0.1,0.1,0.2,0,none,0\n1,0.02,x,0.1,0.1,0.2,0,none,0\n",
            ":3: a value is not a number",
        ),
        (
            "sample,time_s,res_speed,res_pressure,res_temperature,res_combined,detected,fault,confidence\n"
            "0,0.0,0.1,0.1,0.1,0.2,0,broken_wheel,0\n",
            "unknown fault 'broken_wheel'",
        ),
        ("\x00\xff\xfe garbage", "not"),
    ],
)
def test_bad_trace_is_one_clear_line(tmp_path, capsys, content, expect):
    path = tmp_path / "trace.csv"
    if content is not None:
        path.write_bytes(content.encode("latin-1"))
    rc = main(["report", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1
    assert str(path) in err and expect in err
    assert not (tmp_path / "o").exists()


def test_truth_or_log_of_another_run(run_dir, tmp_path, capsys):
    short = tmp_path / "short.csv"
    short.write_text("\n".join((run_dir / "truth.csv").read_text().splitlines()[:100]) + "\n")
    rc = main(["report", str(run_dir / "trace.csv"), "--truth", str(short), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and str(short) in err and "no truth row" in err
    other = tmp_path / "other.log"
    record(Scenario(name="other", samples=300, seed=2), other)
    rc = main(["report", str(run_dir / "trace.csv"), "--log", str(other), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "300 samples" in err and "1400 rows" in err


def test_missing_matplotlib_is_one_line(run_dir, tmp_path):
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "from diagd.cli import main\n"
        f"sys.exit(main(['report', {str(run_dir / 'trace.csv')!r}, '--out', {str(tmp_path)!r}]))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "diagd report needs matplotlib: pip install 'diagd[plot]'"


def test_rerun_with_another_model_is_flagged(run_dir, tmp_path):
    from dataclasses import replace

    from diagd.cli.report import rerun
    from diagd.diagnosis.pipeline import Diagnoser

    trace = read_trace(run_dir / "trace.csv")
    same = Diagnoser.from_file()
    v, mismatch = rerun(trace, [run_dir / "bus.log"], same)
    assert mismatch == ""
    assert v.class_outputs.shape == (len(trace), 5)
    # The same engine model with tighter thresholds: residuals agree, detections do not.
    other = Diagnoser.from_file()
    other.detector = replace(other.detector, combined=other.detector.combined / 3)
    path = other.save(tmp_path / "tight")
    _, mismatch = rerun(trace, [run_dir / "bus.log"], Diagnoser.from_file(path))
    assert "detection differs" in mismatch and "combined residual" not in mismatch
