"""Start-up stays light: `diagd --help` and `diagd replay --help` import none of the heavy
libraries (python-can, cantools and numpy included), `virtual-ecu --help` none of numba, scipy,
matplotlib, dask, pyarrow; and the lazily built parser says what the full one says.

Each check runs in a fresh interpreter (a subprocess) and looks at ``sys.modules`` after the
command line was parsed, so what an earlier test imported does not hide an import.
"""

from __future__ import annotations

import argparse
import json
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
    """A healthy log without a problem logs nothing and writes no cache: no logging, tempfile
    or difflib (3-4 ms of start-up together), nor the daemon's option machinery."""
    import dataclasses

    from virtual_ecu.record import record
    from virtual_ecu.scenario import load_scenario

    log = tmp_path / "two.log"
    record(dataclasses.replace(load_scenario("healthy"), samples=1), log)
    probe = (
        f"import sys\nfrom diagd.cli import main\nmain(['replay', '-q', {str(log)!r}])\n"
        "print(' '.join(sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    mods = set(r.stdout.split())
    assert "diagd.runtime.bulk_replay" in mods  # it did replay
    unused = {"logging", "tempfile", "difflib", "diagd.cli.live", "diagd.cli.service_config"}
    assert not mods & unused, sorted(mods & unused)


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
