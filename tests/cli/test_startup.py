"""Start-up stays light: `diagd --help` and `diagd replay --help` import none of the heavy
libraries (python-can, cantools and numpy included), `virtual-ecu --help` none of numba, scipy,
matplotlib, dask, pyarrow; and the lazily built parser says what the full one says.

Each check runs in a fresh interpreter (a subprocess) and looks at ``sys.modules`` after the
command line was parsed, so what an earlier test imported does not hide an import.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import pytest

from diagd.cli import SUBCOMMANDS, build_parser

# What no help text needs (numba: 0.8 s, scipy 0.5 s, matplotlib, dask, pyarrow: each more
# than the whole of `diagd --help`); python-can, cantools and numpy are only needed once a bus,
# a DBC or a model is used.
NEVER = ("numba", "scipy", "matplotlib", "dask", "pyarrow", "pandas")
NOT_FOR_HELP = ("can", "cantools", "numpy", "msgpack", "prometheus_client", "isotp", "udsoncan")

PROBE = """
import json, sys
{main}
try:
    main({argv!r})
except SystemExit:
    pass
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}})), file=sys.stderr)
"""


def imported(argv: list[str], main: str = "from diagd.cli import main") -> set[str]:
    r = subprocess.run(
        [sys.executable, "-c", PROBE.format(main=main, argv=argv)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip(), "printed no help"
    return set(json.loads(r.stderr.strip().splitlines()[-1]))


@pytest.mark.parametrize(
    "argv", [["--help"], ["replay", "--help"], ["--version"], ["train", "--help"]]
)
def test_help_imports_none_of_the_heavy_libraries(argv):
    mods = imported(argv)
    assert not mods & set(NEVER), sorted(mods & set(NEVER))
    assert not mods & set(NOT_FOR_HELP), sorted(mods & set(NOT_FOR_HELP))


def test_virtual_ecu_help_imports_none_of_the_heaviest():
    mods = imported(["--help"], main="from virtual_ecu.cli import main")
    assert not mods & set(NEVER), sorted(mods & set(NEVER))


def test_help_lists_each_subcommand_as_its_module_registers_it():
    full = build_parser()
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    registered = {a.dest: a.help for a in sub._choices_actions}
    assert registered == SUBCOMMANDS  # same names, order and help lines
    assert list(registered) == list(SUBCOMMANDS)
    # the lazy parser prints the same help, word for word
    assert build_parser(()).format_help() == full.format_help()


def test_only_the_chosen_subcommand_module_is_imported():
    mods = subprocess.run(
        [sys.executable, "-c",
         "import sys\nfrom diagd.cli import parse\nparse(['replay', 'x.log'])\n"
         "print(' '.join(m for m in sys.modules if m.startswith('diagd.cli.')))"],
        capture_output=True, text=True, timeout=60,
    ).stdout.split()  # fmt: skip
    assert "diagd.cli.replay" in mods
    for other in ("train", "evaluate", "report", "monitor", "fleet", "demo", "signals"):
        assert f"diagd.cli.{other}" not in mods
    # `diagd replay ...` has no daemon option before it: the daemon's parser is not built
    assert "diagd.cli.live" not in mods and "diagd.cli.service_config" not in mods


@pytest.mark.parametrize(
    "argv",
    [
        ["replay", "--stream", "--trace", "t.csv", "-q", "a.log", "b.log"],
        ["replay", "a.log"],
        ["config", "example"],
        ["evaluate", "run.log", "--truth", "t.csv", "--json"],
        ["replay", "--no-such-option", "a.log"],
        ["replay"],
    ],
)
def test_a_command_line_that_starts_with_its_subcommand_parses_as_the_full_parser_does(argv):
    """`parse` takes one pass with the subcommand's parser alone there (start-up); what it gives
    is what the full parser (daemon options and every subcommand) gives for the same line."""
    from diagd.cli import parse

    try:
        full = vars(build_parser().parse_args(argv))
    except SystemExit:  # a line the full parser refuses is refused by the fast one too
        with pytest.raises(SystemExit):
            parse(argv)
        return
    fast = vars(parse(argv))
    assert fast["command"] == argv[0]
    assert {k: full[k] for k in fast} == fast  # the daemon's own defaults are all it lacks
    assert set(full) - set(fast) <= {a.dest for a in build_parser(())._actions}


def test_a_short_replay_imports_nothing_it_does_not_use(tmp_path):
    """A healthy log without a problem logs nothing and, its caches warm, writes none: no
    logging, tempfile or difflib, no tomllib (the shipped map's content is cached), sqlite3
    (no DTC store asked for), gzip (the log is not gzipped), nor the daemon's option machinery.
    The first run (cold caches) may import what writing them needs; the second may not."""
    import dataclasses

    from virtual_ecu.record import record
    from virtual_ecu.scenario import load_scenario

    log = tmp_path / "two.log"
    record(dataclasses.replace(load_scenario("healthy"), samples=1), log)
    probe = (
        f"import gc, sys\nfrom diagd.cli import main\nmain(['replay', '-q', {str(log)!r}])\n"
        "print(gc.isenabled(), ' '.join(sys.modules))"
    )
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    env.pop("DIAGD_NO_DBC_CACHE", None)
    for _ in ("cold", "warm"):
        r = subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, env=env
        )
        assert r.returncode == 0, r.stderr
    enabled, *mods = r.stdout.split()
    assert enabled == "True"  # the collector runs again after the start-up
    assert "diagd.runtime.bulk_replay" in mods  # it did replay
    unused = {"logging", "tempfile", "difflib", "tomllib", "sqlite3", "gzip"}
    unused |= {"diagd.cli.live", "diagd.cli.service_config", "diagd.dtc.store"}
    assert not set(mods) & unused, sorted(set(mods) & unused)


def test_the_collector_waits_out_a_replays_start_up_and_runs_for_its_work(tmp_path, monkeypatch):
    """No collection while diagd.startup holds it (imports, DBC, model, DTC memory); it is
    held until build_components has loaded them, and enabled again after."""
    import dataclasses
    import gc

    from diagd import startup
    from diagd.cli import components, main
    from virtual_ecu.record import record
    from virtual_ecu.scenario import load_scenario

    log = tmp_path / "two.log"
    record(dataclasses.replace(load_scenario("healthy"), samples=20), log)
    seen = {"held_at_build": None, "collections_held": 0, "ready_at_work": None}
    build = components.build_components

    def spy_build(*a, **k):
        seen["held_at_build"] = startup.held() and not gc.isenabled()
        parts = build(*a, **k)
        seen["ready_at_work"] = not startup.held() and gc.isenabled()
        return parts

    def on_gc(phase, info):
        if phase == "start" and startup.held():
            seen["collections_held"] += 1

    monkeypatch.setattr(components, "build_components", spy_build)
    gc.callbacks.append(on_gc)
    try:
        assert main(["replay", "-q", str(log)]) == 0
    finally:
        gc.callbacks.remove(on_gc)
    assert seen == {"held_at_build": True, "collections_held": 0, "ready_at_work": True}
    assert gc.isenabled() and gc.get_freeze_count() == 0  # in-process: nothing frozen
    # a command outside the held set (here `config example`) runs with the collector on
    from diagd.cli import config

    state = []
    monkeypatch.setattr(config, "run_example", lambda args: state.append(gc.isenabled()) or 0)
    assert main(["config", "example"]) == 0 and state == [True]


def test_startup_hold_and_ready_restore_the_collector_as_they_found_it():
    import gc

    from diagd import startup

    assert gc.isenabled()
    startup.hold()
    assert not gc.isenabled() and startup.held()
    startup.ready()
    assert gc.isenabled() and not startup.held()
    startup.ready()  # twice: nothing more
    assert gc.isenabled()
    gc.disable()  # someone else's choice: hold() and ready() leave it alone
    try:
        startup.hold()
        assert not startup.held()
        startup.ready()
        assert not gc.isenabled()
    finally:
        gc.enable()
    before = gc.get_freeze_count()
    startup.hold(freeze=True)
    startup.ready()
    try:
        assert gc.get_freeze_count() > before and gc.isenabled()
    finally:
        gc.unfreeze()


def test_parse_gives_the_chosen_subcommand_its_own_options():
    from diagd.cli import parse

    args = parse(["-i", "virtual", "replay", "--stream", "a.log"])
    assert args.command == "replay" and args.stream and args.logs == ["a.log"]
    assert args.interface == "virtual"  # a top-level option before the subcommand
    args = parse(["-i", "virtual", "--no-uds"])
    assert args.command is None and args.no_uds
    with pytest.raises(SystemExit):
        parse(["replay", "--no-such-option", "a.log"])
    with pytest.raises(SystemExit):
        parse(["no-such-command"])


def test_replay_runs_one_blas_thread_unless_the_user_chose(monkeypatch):
    """Its small matrix products: OpenBLAS's threads cost more than they save (replay.py)."""
    from diagd.cli import replay

    for name in replay._BLAS_THREADS:
        monkeypatch.setenv(name, "")  # restored (or removed) after the test
    monkeypatch.delitem(sys.modules, "numpy")  # as in a fresh `diagd replay` process
    replay._one_blas_thread()
    assert replay.os.environ["OPENBLAS_NUM_THREADS"] == "1"
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "")
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    replay._one_blas_thread()
    assert replay.os.environ["OPENBLAS_NUM_THREADS"] == ""  # the user's choice stands
