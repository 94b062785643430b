"""Files shipped with diagd (the DBC, the default model) and content hashes, without cantools.

Both the CAN layer (which parses the DBC) and the model files (which record the DBC only by the
SHA-256 of its bytes) need these, so they live below both.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from diagd.errors import DbcError

DBC_NAME = "engine.dbc"
_PKG = Path(__file__).resolve().parent


def default_dbc_path() -> Path:
    """Path of the shipped ``engine.dbc``: the checkout's ``dbc/`` first, else package data.

    :raises DbcError: when neither exists."""
    checkout = _PKG.parent / "dbc" / DBC_NAME
    if checkout.is_file():
        return checkout
    from importlib import resources  # only an install without the checkout needs it

    try:
        installed = resources.files("diagd.dbc_files") / DBC_NAME
        with resources.as_file(installed) as p:
            if Path(p).is_file():
                return Path(p)
    except (ModuleNotFoundError, FileNotFoundError):
        pass
    raise DbcError(
        f"{DBC_NAME} not found in the checkout or the installed package; pass --dbc FILE"
    )


def default_model_path() -> Path:
    """The shipped default model (``diagd/models/default.npz``)."""
    here = _PKG / "models" / "default.npz"
    if here.is_file():
        return here
    from importlib import resources

    try:
        p = resources.files("diagd.models") / "default.npz"
        with resources.as_file(p) as f:
            return Path(f)
    except (ModuleNotFoundError, FileNotFoundError):
        return here


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes.

    :raises OSError: when the file cannot be read."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def dbc_sha256(path: str | Path | None = None) -> str:
    """Hex SHA-256 of a DBC file (default: the shipped one), as model files record it."""
    return file_sha256(path if path is not None else default_dbc_path())
