"""SIGHUP: the config file and the model file re-read; a good model swapped in with the DTC
memory and the UDS session kept, a corrupt one refused while the old one keeps running."""

from __future__ import annotations

import json
import shutil
import signal

import can
import udsoncan

from diagd.can.busconfig import open_bus, resolve_bus_config
from diagd.diagnosis.modelfile import json_sha256
from diagd.dtc.table import encode_dtc
from diagd.resources import default_model_path
from diagd.uds.tester import UdsTester
from tests.service.helpers import (
    FAULT_SCENARIO,
    SHORT_SCENARIO,
    bus_args,
    events,
    run_ecu,
    start_daemon,
    stop,
    wait_for,
)

EXTENDED = udsoncan.services.DiagnosticSessionControl.Session.extendedDiagnosticSession


def _copy_model(dst_dir, version=None):
    src = default_model_path()
    npz, js = dst_dir / "model.npz", dst_dir / "model.json"
    shutil.copyfile(src.with_suffix(".npz"), npz)
    meta = json.loads(src.with_suffix(".json").read_text())
    if version is not None:  # another valid model: its identity differs
        meta["info"]["diagd_version"] = version
        meta["json_sha256"] = json_sha256(meta)
    js.write_text(json.dumps(meta))
    return npz


def _kinds(ev, kind):
    return [e for e in events(ev) if e["event"] == kind]


def test_sighup_swaps_a_good_model_and_refuses_a_corrupt_one(tmp_path):
    model = _copy_model(tmp_path)
    fault = tmp_path / "fault.toml"
    fault.write_text(FAULT_SCENARIO.format(samples=1000))
    short = tmp_path / "short.toml"
    short.write_text(SHORT_SCENARIO.format(samples=200))
    config = tmp_path / "diagd.toml"
    config.write_text(f'model = "{model.name}"\nquiet = true\n[detection]\nthreshold_scale = 1.0\n')
    bus = bus_args()
    daemon, ev = start_daemon(bus, tmp_path, "--config", config, "--metrics-port", "0")
    group, port = bus[bus.index("-c") + 1], int(bus[bus.index("--port") + 1])
    tbus = open_bus(resolve_bus_config(interface="udp_multicast", channel=group, port=port))
    notifier = can.Notifier(tbus, [], timeout=0.1)
    try:
        run_ecu(bus, "--scenario", fault)  # a MAP sensor fault: P0106 confirmed
        with UdsTester(tbus, notifier) as t:
            assert wait_for(lambda: _confirmed(t) == {encode_dtc("P0106")}, 10)
            # 1. a good new model (another identity); the config file's calibration changes too
            _copy_model(tmp_path, version="v2")
            config.write_text(config.read_text().replace("1.0", "1.5"))
            t.client.change_session(EXTENDED)
            daemon.send_signal(signal.SIGHUP)
            assert wait_for(lambda: _kinds(ev, "reloaded"), 20), events(ev)
            r = _kinds(ev, "reloaded")[0]
            assert r["model_version"] == "default v2"
            assert r["calibration"] == ["detection.threshold_scale"]
            vals = t.client.read_data_by_identifier([0xF186, 0xFD30, 0xFD80]).service_data.values
            assert vals[0xF186] == 3  # the extended session survived
            assert vals[0xFD30] == "default v2"  # the new model's identity
            assert abs(vals[0xFD80] - 1.5) < 1e-3  # the file's new threshold scale
            assert _confirmed(t) == {encode_dtc("P0106")}  # DTC memory kept
            # 2. a corrupt model: refused, with an event; the old one keeps diagnosing
            data = bytearray(model.read_bytes())
            data[len(data) // 2] ^= 0xFF
            model.write_bytes(bytes(data))
            daemon.send_signal(signal.SIGHUP)
            assert wait_for(lambda: _kinds(ev, "reload_refused"), 20), events(ev)
            refused = _kinds(ev, "reload_refused")[0]
            assert "model.npz" in refused["error"] and "checksum" in refused["error"]
            assert t.client.read_data_by_identifier(0xF186).service_data.values[0xF186] == 3
            assert _confirmed(t) == {encode_dtc("P0106")}
        run_ecu(bus, "--scenario", short)
    finally:
        notifier.stop()
        tbus.shutdown()
        rc, err = stop(daemon)
    assert rc == 0, err
    assert "reload refused, the running model is kept" in err and "Traceback" not in err
    stopped = _kinds(ev, "stopped")[0]
    assert stopped["samples"] == 1000 + 200  # diagnosed on after the refusal
    assert len(_kinds(ev, "reloaded")) == 1


def _confirmed(t) -> set[int]:
    r = t.client.get_dtc_by_status_mask(0x08)
    return {d.id for d in r.service_data.dtcs} - {encode_dtc("U0100")}


def test_a_bad_config_on_sighup_is_refused_too(tmp_path):
    config = tmp_path / "diagd.toml"
    config.write_text("quiet = true\n")
    bus = bus_args()
    daemon, ev = start_daemon(bus, tmp_path, "--config", config, "--no-uds")
    try:
        config.write_text("quiet = true\nmetrics_prot = 9108\n")
        daemon.send_signal(signal.SIGHUP)
        assert wait_for(lambda: _kinds(ev, "reload_refused"), 20)
        assert "did you mean 'metrics_port'" in _kinds(ev, "reload_refused")[0]["error"]
        config.write_text("quiet = true\nevents_keep = 3\n")  # takes a restart: said so
        daemon.send_signal(signal.SIGHUP)
        assert wait_for(lambda: _kinds(ev, "reload_needs_restart"), 20)
        assert _kinds(ev, "reload_needs_restart")[0]["keys"] == ["events_keep"]
    finally:
        rc, err = stop(daemon)
    assert rc == 0, err
