"""The Prometheus endpoint, scraped over HTTP on 127.0.0.1 while the virtual ECU runs."""

from __future__ import annotations

import subprocess
import time
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

from tests.service.helpers import BIN, bus_args, events, start_daemon, stop, wait_for

PAPER_DTCS = {"P0336", "P0106", "P0111", "P026C", "P2279"}  # the paper scenario's five faults


def scrape(address: str) -> dict[str, list]:
    with urllib.request.urlopen(f"http://{address}/metrics", timeout=5) as r:
        assert r.status == 200
        assert r.headers["Content-Type"].startswith("text/plain")
        text = r.read().decode()
    out: dict[str, list] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out.setdefault(s.name, []).append(s)
    return out


def value(m: dict, name: str, **labels) -> float:
    for s in m.get(name, []):
        if all(s.labels.get(k) == v for k, v in labels.items()):
            return s.value
    raise KeyError(f"{name}{labels}")


def test_metrics_move_while_the_ecu_runs_and_the_five_dtcs_appear(tmp_path):
    bus = bus_args()
    daemon, ev = start_daemon(bus, tmp_path, "-q", "--metrics-port", "0")
    ecu = None
    try:
        address = next(e for e in events(ev) if e["event"] == "started")["metrics"]
        assert address.startswith("127.0.0.1:")  # loopback unless --metrics-address
        m0 = scrape(address)
        assert value(m0, "diagd_samples_diagnosed_total") == 0
        assert value(m0, "diagd_model_info", version="default") == 1
        assert value(m0, "diagd_residual_threshold", channel="pressure", bound="upper") > 0
        assert value(m0, "diagd_residual_threshold", channel="pressure", bound="lower") < 0
        ecu = subprocess.Popen(
            [str(BIN / "virtual-ecu"), "run", *bus, "--speed", "10", "--quiet"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert wait_for(
            lambda: value(scrape(address), "diagd_samples_diagnosed_total") > 100, 20, 0.2
        )
        m1 = scrape(address)
        time.sleep(1.0)
        m2 = scrape(address)
        for name in ("diagd_samples_diagnosed_total", "diagd_frames_accepted_total"):
            assert value(m2, name) > value(m1, name) > 0, name
        assert value(m2, "diagd_diagnosis_latency_seconds_count") > 0
        assert value(m2, "diagd_state", state="running") == 1
        assert "diagd_residual" in m2 and "diagd_combined_residual" in m2
        assert value(m2, "diagd_frames_rejected_total", reason="crc") == 0
        assert ecu.wait(timeout=60) == 0, ecu.stderr.read()

        def confirmed() -> set[str]:
            m = scrape(address)
            return {
                s.labels["code"]
                for s in m["diagd_dtc_status"]
                if s.labels["bit"] == "confirmed_dtc" and s.value == 1
            }

        assert wait_for(lambda: confirmed() >= PAPER_DTCS, 10, 0.2), confirmed()
        m3 = scrape(address)
        assert confirmed() - {"U0100"} == PAPER_DTCS
        assert value(m3, "diagd_samples_diagnosed_total") == 6000
        assert int(value(m3, "diagd_dtc_status_byte", code="P0106")) & 0x08
        assert value(m3, "diagd_events_total", event="dtc_status") > 0
        assert value(m3, "diagd_bus_errors_total") == 0
        assert "process_resident_memory_bytes" in m3
    finally:
        if ecu is not None and ecu.poll() is None:
            ecu.kill()
        rc, err = stop(daemon)
    assert rc == 0, err


def test_docs_name_the_metrics_served_and_the_panel_is_json(tmp_path):
    """docs/monitoring.md's table against what a fresh daemon's registry exposes."""
    import argparse
    import json
    import re
    from pathlib import Path

    from prometheus_client import generate_latest

    from diagd.cli.components import build_components, make_session
    from diagd.runtime.events import EventLog
    from diagd.runtime.metrics import DaemonMetrics

    parts = build_components(argparse.Namespace(dbc=None, model=None, store=tmp_path / "s.db"))
    try:
        session = make_session(parts, EventLog())
        m = DaemonMetrics(session, model_version="v", model_hash="h", preset="p")
        m.observe_latency(0.001)
        text = generate_latest(m.registry).decode()
        served = {
            f.name
            for f in text_string_to_metric_families(text)
            if not f.name.endswith("_created") and not f.name.startswith("process_")
        }
    finally:
        parts["store"].close()
    doc = (Path(__file__).resolve().parents[2] / "docs" / "monitoring.md").read_text()
    named = set(re.findall(r"`(diagd_[a-z_]+)`", doc))
    # families are named without _total; the residual gauges appear once a sample was diagnosed
    later = {"diagd_residual", "diagd_combined_residual", "diagd_detected", "diagd_warming_up"}
    assert {n.removesuffix("_total") for n in named} - later <= served
    assert served <= {n.removesuffix("_total") for n in named}  # and nothing undocumented
    panel = re.search(r"```json\n(.*?)```", doc, re.S).group(1)
    assert json.loads(panel)["type"] == "timeseries"
