"""`diagd --config FILE`, `diagd config check|example`: keys from the live options, precedence
command line > file > environment, calibration under the settings written over UDS."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from diagd.can.busconfig import resolve_bus_config
from diagd.cli import build_parser, live, service_config
from diagd.cli.options import bus_args
from tests.service.helpers import BIN


def _args(*argv):
    args = build_parser().parse_args([str(a) for a in argv])
    calibration = live._load_config(args)
    return args, calibration


def test_every_live_option_is_a_key_and_examples_name_only_keys():
    table = live.config_table()
    keys = set(table)
    for key in ("interface", "channel", "bitrate", "port", "dbc", "model", "store", "events",
                "events_max_bytes", "events_keep", "no_uds", "uds_rx", "uds_secret_file",
                "metrics_port", "metrics_address", "duration", "max_runtime", "quiet"):  # fmt: skip
        assert key in keys, key
    assert "config" not in keys and "help" not in keys and "version" not in keys
    assert set(service_config.EXAMPLES) <= keys


def test_file_fills_what_the_command_line_does_not_say(tmp_path):
    cfg = tmp_path / "d.toml"
    cfg.write_text(
        'interface = "udp_multicast"\nchannel = "ff11::1"\nport = 45000\nuds_rx = 0x7E2\n'
        'metrics_port = 9108\nno_uds = true\nmodel = "models/m.npz"\nevents = "ev.jsonl"\n'
        "max_runtime = 5\n[detection]\nthreshold_scale = 2.0\n[isolation]\nthreshold = 0.6\n"
    )
    args, cal = _args("--config", cfg, "--channel", "ff11::2", "--uds-rx", "0x7E1")
    assert args.interface == "udp_multicast" and args.port == 45000 and args.metrics_port == 9108
    assert args.channel == "ff11::2"  # the command line wins
    assert args.uds_rx == 0x7E1  # given, even though equal to the default
    assert args.no_uds is True and args.duration == 5.0
    assert args.model == tmp_path / "models" / "m.npz"  # relative to the file's folder
    assert args.events == str(tmp_path / "ev.jsonl")
    assert args.metrics_address == "127.0.0.1"  # untouched default
    assert cal == {"detection.threshold_scale": 2.0, "isolation.threshold": 0.6}


def test_file_wins_over_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    cfg = tmp_path / "d.toml"
    cfg.write_text('interface = "udp_multicast"\n')
    args, _ = _args("--config", cfg)
    resolved = resolve_bus_config(**bus_args(args))
    assert resolved["interface"] == "udp_multicast"
    no_file, _ = _args()
    assert resolve_bus_config(**bus_args(no_file))["interface"] == "virtual"


def test_settings_written_over_uds_win_over_the_file(tmp_path):
    from diagd.diagnosis.pipeline import Diagnoser
    from diagd.dtc.store import DtcStore
    from diagd.runtime.events import EventLog

    d = Diagnoser.from_file()
    base = d.detector.hi
    store = DtcStore(tmp_path / "s.sqlite3")
    try:
        parts = {"diagnoser": d, "store": store}
        cal = {"detection.threshold_scale": 2.0, "detection.filter_x": 0.8}
        svc = live.LiveService(None, {}, None, parts, EventLog(), None, cal)
        assert svc.apply_settings() == []
        assert d.detector.hi == pytest.approx(tuple(2.0 * v for v in base))
        store.set_setting("detection.threshold_scale", 1.5)  # what a UDS write persists
        d2 = Diagnoser.from_file()
        svc2 = live.LiveService(None, {}, None, {"diagnoser": d2, "store": store}, EventLog(),
                                None, cal)  # fmt: skip
        svc2.apply_settings()
        assert d2.detector.hi == pytest.approx(tuple(1.5 * v for v in base))
        assert d2.detector.filter_x == 0.8  # the file's, where UDS wrote nothing
    finally:
        store.close()


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("metrics_prot = 9108\n", ["unknown key 'metrics_prot'", "did you mean 'metrics_port'"]),
        ("[detection]\nthreshold_scal = 2\n", ["did you mean 'detection.threshold_scale'"]),
        ("uds_rx = 0x900\n", ["uds_rx", "11-bit"]),
        ("no_uds = 1\n", ["no_uds", "true or false"]),
        ("[detection]\nthreshold_scale = 50\n", ["threshold_scale", "outside"]),
        ("port = [\n", ["not valid TOML"]),
    ],
)
def test_a_bad_file_is_one_line_and_exit_2(tmp_path, capsys, text, words):
    from diagd.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    for argv in (["--config", cfg], ["config", "check", cfg]):
        assert main([str(a) for a in argv]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"diagd: error: {cfg}: "), lines
        for w in words:
            assert w in lines[0], lines[0]


def test_a_typo_as_the_user_sees_it(tmp_path):
    cfg = tmp_path / "diagd.toml"
    cfg.write_text('interface = "udp_multicast"\nmetrics_prot = 9108\n')
    r = subprocess.run(
        [str(BIN / "diagd"), "--config", cfg], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == (
        f"diagd: error: {cfg}: unknown key 'metrics_prot' (did you mean 'metrics_port'?)\n"
    )


def test_example_names_every_key_and_checks_clean_when_uncommented(tmp_path, capsys):
    from diagd.cli import main

    assert main(["config", "example"]) == 0
    on = []
    for line in capsys.readouterr().out.splitlines():  # uncomment every setting
        if line.startswith("#") and not line.startswith("# ") and not line.startswith("##"):
            line = line[1:]
        on.append(line)
    table = live.config_table()
    primary = {service_config.primary_key(a) for a in table.values()}
    for key in primary:
        assert any(line.startswith(f"{key} = ") for line in on), key
    full = tmp_path / "full.toml"
    full.write_text("\n".join(on) + "\n")
    cfg = service_config.read(full, table)
    assert {service_config.primary_key(table[k]) for k in primary} == primary
    assert len(cfg.options) == len(primary) and len(cfg.calibration) == 4
    assert main(["config", "check", str(full)]) == 0
    assert f"{full}: ok" in capsys.readouterr().out


def test_the_shipped_service_config_checks_clean():
    shipped = Path(__file__).resolve().parents[2] / "packaging" / "systemd" / "diagd.toml"
    cfg = service_config.read(shipped, live.config_table())
    assert cfg.options["metrics_address"] == "::1"  # the unit allows AF_INET6, not AF_INET


def test_events_rotation_needs_a_file(capsys):
    from diagd.cli import main

    assert main(["-i", "virtual", "--events", "-", "--events-max-bytes", "100"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("diagd: error: --events-max-bytes") and err.count("\n") == 1
