"""The ambient each log of a fleet was driven at: ``--ambients FILE.csv`` and the fixed
``--ambient-kpa`` / ``--ambient-degc``.

A fleet's vehicles drive at other altitudes and temperatures than the one the model was trained
at; a model trained with ``diagd train --ambient-kpa/--ambient-degc`` holds there when it is told
the ambient (docs/method.md, ambient pressure and temperature). The CSV file has a header and
the columns ``vehicle``, ``log``, ``ambient_kpa``, ``ambient_degc`` (any order; ``vehicle`` or
``log`` may be left out, as may one of the two values). A row names a vehicle (as
``--vehicle-from`` names it) or a log (its URL or path as given, or its file name); an empty
cell is not known. Each value of a log is taken from the first that has it: the log's row, its
vehicle's row, the fixed option. A signal map's per-sample ambient comes before all of them.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from diagd.fleet.deps import FleetError

COLUMNS = ("vehicle", "log", "ambient_kpa", "ambient_degc")
VALUES = ("ambient_kpa", "ambient_degc")
MAX_ROWS = 1_000_000


@dataclass(frozen=True)
class Ambient:
    """A log's ambient pressure, kPa, and temperature, degC (None: not known)."""

    ambient_kpa: float | None = None
    ambient_degc: float | None = None

    def over(self, other: Ambient) -> Ambient:
        """This one's values, ``other``'s where this one has none."""
        return Ambient(
            self.ambient_kpa if self.ambient_kpa is not None else other.ambient_kpa,
            self.ambient_degc if self.ambient_degc is not None else other.ambient_degc,
        )


def _ranges() -> dict[str, tuple[float, float]]:
    from diagd.diagnosis.ambient import AMBIENT_DEGC_RANGE, AMBIENT_KPA_RANGE

    return {"ambient_kpa": AMBIENT_KPA_RANGE, "ambient_degc": AMBIENT_DEGC_RANGE}


class AmbientTable:
    """The ambients of ``--ambients`` (None: no file) over the fixed ``default``."""

    def __init__(self, path: str | Path | None = None, default: Ambient = Ambient()) -> None:
        self.default = default
        self.by_vehicle: dict[str, Ambient] = {}
        self.by_log: dict[str, Ambient] = {}
        if path is not None:
            self._read(Path(path))

    def _read(self, path: Path) -> None:
        where = f"--ambients {path}"
        try:
            with path.open(newline="", encoding="utf-8-sig") as fh:
                rows = list(csv.reader(fh))
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise FleetError(f"{where}: cannot read it ({exc})") from None
        if not rows:
            raise FleetError(f"{where}: empty; the header names {', '.join(COLUMNS)}")
        if len(rows) > MAX_ROWS + 1:
            raise FleetError(f"{where}: more than {MAX_ROWS:,} rows")
        header = [h.strip() for h in rows[0]]
        unknown = [h for h in header if h not in COLUMNS]
        if unknown or len(set(header)) != len(header):
            raise FleetError(
                f"{where}: line 1: the header names {', '.join(COLUMNS)} (each once), got "
                f"{', '.join(map(repr, header))}"
            )
        if not {"vehicle", "log"} & set(header) or not set(VALUES) & set(header):
            raise FleetError(
                f"{where}: line 1: needs a vehicle or log column and ambient_kpa or ambient_degc"
            )
        ranges = _ranges()
        for n, cells in enumerate(rows[1:], start=2):
            if not any(c.strip() for c in cells):
                continue  # a blank line
            if len(cells) != len(header):
                raise FleetError(
                    f"{where}: line {n}: {len(cells)} cells, the header has {len(header)}"
                )
            row = dict(zip(header, (c.strip() for c in cells), strict=True))
            vehicle, log = row.get("vehicle", ""), row.get("log", "")
            if bool(vehicle) == bool(log):
                raise FleetError(f"{where}: line {n}: name a vehicle or a log (one of the two)")
            values: dict[str, float | None] = {}
            for key in VALUES:
                values[key] = _value(row.get(key, ""), key, ranges[key], f"{where}: line {n}")
            amb = Ambient(**values)
            table, name = (self.by_log, log) if log else (self.by_vehicle, vehicle)
            if name in table:
                raise FleetError(f"{where}: line {n}: {name!r} given twice")
            table[name] = amb

    @property
    def gives_any(self) -> bool:
        """Whether some log may be given an ambient (a row, or a fixed value)."""
        return bool(self.by_log or self.by_vehicle) or self.default != Ambient()

    def for_log(self, url: str, vehicle: str | None) -> Ambient:
        """The ambient of the log at ``url`` (its path or URL as listed) of ``vehicle``."""
        own = self.by_log.get(url) or self.by_log.get(PurePosixPath(url).name) or Ambient()
        veh = self.by_vehicle.get(vehicle or "", Ambient())
        return own.over(veh).over(self.default)


def _value(text: str, key: str, bounds: tuple[float, float], where: str) -> float | None:
    if text == "":
        return None
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    lo, hi = bounds
    if not (math.isfinite(v) and lo <= v <= hi):
        unit = "kPa" if key == "ambient_kpa" else "degC"
        raise FleetError(f"{where}: {key} {text!r} is not a number in {lo:g}..{hi:g} {unit}")
    return v
