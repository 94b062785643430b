import pytest


def pytest_collection_modifyitems(config, items):
    # socketcan tests need a real vcan0; skip them (not fail) where there is none.
    import os

    if os.path.exists("/sys/class/net/vcan0"):
        return
    skip = pytest.mark.skip(reason="no vcan0 here (run tests/vm/ or on Linux with vcan)")
    for item in items:
        if "socketcan" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def bench():
    """``bench(name)``: the module of ``bench/<name>.py`` (the benches are scripts, not a
    package), for tests that run a bench's code."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "bench"

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"{name}_bench", root / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load
