"""The fleet's optional packages (``pip install 'diagd[fleet]'``) and its error class.

The base install needs none of dask, distributed, pyarrow or fsspec; :func:`require` imports
them when ``diagd fleet`` starts and raises :class:`MissingExtra` (one line: what is missing
and the extra to install) where one is absent.
"""

from __future__ import annotations

import importlib

from diagd.errors import DiagdError

INSTALL_HINT = "pip install 'diagd[fleet]'"
# import name -> what to tell the user is missing
PACKAGES: dict[str, str] = {
    "dask": "dask",
    "distributed": "dask[distributed]",
    "pyarrow": "pyarrow",
    "fsspec": "fsspec",
}


class FleetError(DiagdError):
    """A fleet run cannot start or go on (bad option, unreachable scheduler, busy RESULTS)."""


class MissingExtra(FleetError):
    """A package of the ``fleet`` extra is not installed."""


def missing(names: tuple[str, ...] = tuple(PACKAGES)) -> list[str]:
    """The packages of ``names`` that do not import here."""
    out = []
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            out.append(PACKAGES.get(name, name))
    return out


def require(what: str = "diagd fleet", names: tuple[str, ...] = tuple(PACKAGES)) -> None:
    """Raise MissingExtra unless every package of ``names`` imports."""
    gone = missing(names)
    if gone:
        raise MissingExtra(f"{what} needs {', '.join(gone)}: {INSTALL_HINT}")
