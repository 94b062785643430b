"""Where compiled code is cached: a folder that can be written, or the user's cache folder.

Both compiled paths (``llvmkernels``' object code, numba's cache for ``stepkernel``) keep their
code next to the package where it is writable, and otherwise under :func:`user_cache_root`, so
that a read-only install works.
"""

from __future__ import annotations

import os
from pathlib import Path


def writable(folder: Path) -> bool:
    """Can files be created in ``folder`` (created if missing)? Tried, as numba does: as root,
    permission bits say nothing, only a read-only file system refuses."""
    import tempfile  # here: a replay of a short log never asks

    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".diagd-probe-"):
            pass
    except OSError:
        return False
    return True


def user_cache_root() -> Path:
    """``$XDG_CACHE_HOME/diagd`` (``~/.cache/diagd`` without it)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "diagd"
