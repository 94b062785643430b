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
