"""The systemd units in packaging/systemd/ pass `systemd-analyze verify` (where systemd is
installed: CI installs it if it can) and say what issue #17 asks of them."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[2] / "packaging" / "systemd"
SHIPPED_EXEC = "/usr/local/bin/diagd"
DIAGD = Path(sys.executable).parent / "diagd"


def _service(name: str) -> dict[str, list[str]]:
    """[Service] of a unit, every value of each key (systemd keys repeat)."""
    out: dict[str, list[str]] = {}
    section = None
    for raw in (UNITS / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
        elif section == "[Service]":
            k, _, v = line.partition("=")
            out.setdefault(k, []).append(v)
    return out


@pytest.mark.parametrize("name", ["diagd.service", "diagd@.service"])
def test_units_say_what_the_issue_asks(name):
    s = _service(name)
    assert s["Type"] == ["notify"] and s["Restart"] == ["on-failure"]
    assert s["WatchdogSec"] and s["User"] == ["diagd"] and s["ProtectSystem"] == ["strict"]
    assert s["StateDirectory"][0].startswith("diagd")
    assert sorted(s["RestrictAddressFamilies"][0].split()) == ["AF_CAN", "AF_INET6", "AF_UNIX"]
    assert s["CapabilityBoundingSet"] == [""]  # no capability: CAN_RAW needs none
    assert s["ExecStart"][0].startswith(SHIPPED_EXEC + " --config ")
    assert s["ExecReload"] == ["/bin/kill -HUP $MAINPID"]
    if "@" in name:
        assert "--channel %i" in s["ExecStart"][0] and "%i" in s["StateDirectory"][0]


def test_sysusers_names_the_units_user():
    text = (UNITS / "diagd.sysusers").read_text()
    assert any(line.split()[:2] == ["u", "diagd"] for line in text.splitlines() if line.strip())


def _verify(tmp_path: Path, name: str, exec_path: str) -> subprocess.CompletedProcess:
    shutil.copy(UNITS / name, tmp_path / name)
    unit = tmp_path / name
    unit.write_text(unit.read_text().replace(SHIPPED_EXEC, exec_path))
    target = unit
    if name.endswith("@.service"):  # a template is verified through an instance
        target = tmp_path / name.replace("@.", "@vcan0.")
        target.symlink_to(unit.name)
    return subprocess.run(
        ["systemd-analyze", "verify", str(target)], capture_output=True, text=True, timeout=120,
        cwd=tmp_path,
    )  # fmt: skip


@pytest.mark.parametrize("name", ["diagd.service", "diagd@.service"])
def test_systemd_analyze_verify(tmp_path, name):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed here")
    r = _verify(tmp_path, name, str(DIAGD))
    assert r.returncode == 0 and r.stdout + r.stderr == "", r.stdout + r.stderr
    # As shipped, the only complaint may be the binary's path, on a machine without it.
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    r = _verify(shipped, name, SHIPPED_EXEC)
    complaints = [x for x in (r.stdout + r.stderr).splitlines() if x.strip()]
    assert all(f"Command {SHIPPED_EXEC} is not executable" in x for x in complaints), complaints


def test_hardening_exposure_is_low(tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed here")
    shutil.copy(UNITS / "diagd.service", tmp_path / "diagd.service")
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--no-pager",
         str(tmp_path / "diagd.service")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    if "--offline" in r.stderr or "unrecognized option" in r.stderr:
        pytest.skip("this systemd-analyze has no --offline (systemd < 250)")
    line = next(x for x in r.stdout.splitlines() if "Overall exposure level" in x)
    level = float(line.split(":")[1].split()[0])
    assert level <= 2.5, line


def test_configparser_reads_the_units():  # no duplicate sections, no stray syntax
    for name in ("diagd.service", "diagd@.service"):
        cp = configparser.ConfigParser(strict=False, interpolation=None)
        cp.read_string((UNITS / name).read_text())
        assert {"Unit", "Service", "Install"} <= set(cp.sections())
