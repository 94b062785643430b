"""The CAN layer's small caches on disk (the DBC layout, the signal maps' TOML content): where
they sit and how an entry is written.

Both sit in ``$XDG_CACHE_HOME/diagd/<kind>`` (``~/.cache/diagd/<kind>``); ``DIAGD_NO_DBC_CACHE=1``
turns both off. An entry is written atomically (a reader sees the old file or the new one), and
a cache that cannot be written (read-only home, full disk) is no error.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

ENV_OFF = "DIAGD_NO_DBC_CACHE"  # one switch for the caches of a bus description


def cache_dir(kind: str) -> Path | None:
    """Where the entries of ``kind`` (``dbc``, ``toml``) live (None: the caches are off)."""
    if os.environ.get(ENV_OFF, "") not in ("", "0"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "diagd" / kind


def write_json(path: Path, entry: Any) -> bool:
    """Store ``entry`` as JSON at ``path``, atomically; False when it cannot be written."""
    import tempfile  # here: only the first run with a file writes its entry

    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem[:12]}-", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(entry, fh)
        os.replace(tmp, path)
    except OSError:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        return False
    return True


__all__ = ["ENV_OFF", "cache_dir", "write_json"]
