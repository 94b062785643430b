"""Which decoder a DBC and a signal map call for, and the IDs diagd itself uses on that bus.

The shipped map describes ``engine.dbc``'s two paired, E2E-protected frames: those are decoded
by :class:`diagd.can.decoder.FrameDecoder` (the compiled fast path, samples paired by alive
counter, exactly as before signal maps existed). Any other map is a vehicle's own layout:
:class:`diagd.can.mapped.MappedDecoder` samples it on the map's grid.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from diagd.can.decoder import FrameDecoder
from diagd.can.signalmap import (
    DEFAULT_TX,
    DEFAULT_UDS,
    SignalMap,
    default_signal_map,
    parse_signal_map,
)

if TYPE_CHECKING:  # imported by decoder_for for a vehicle's map only (replay of engine.dbc: not)
    from diagd.can.mapped import MappedDecoder


def signal_map_of(stored: Mapping[str, Any] | None, source: str = "the model file") -> SignalMap:
    """The map a model file stores (plain data), or the shipped one for None."""
    if stored is None:
        return default_signal_map()
    return parse_signal_map(stored, source=f"{source} (signals)")


def is_paired_layout(smap: SignalMap) -> bool:
    """True when ``smap`` reads what the shipped map reads (IDs of [tx]/[uds] aside)."""
    ref = default_signal_map().to_dict()
    mine = smap.to_dict()
    return all(mine[k] == ref[k] for k in ("sample_time", "outputs", "inputs", "messages"))


def decoder_for(
    db, smap: SignalMap | None = None, *, limits: Mapping[str, Any] | None = None
) -> FrameDecoder | MappedDecoder:
    """The decoder for ``db`` read through ``smap`` (default: the shipped map).

    :raises DbcError: the paired layout's messages are missing or cannot be compiled.
    :raises SignalMapError: the map does not fit ``db``."""
    if smap is None or is_paired_layout(smap):
        return FrameDecoder(db, limits=limits)
    from diagd.can.mapped import MappedDecoder

    return MappedDecoder(db, smap, limits=limits)


def bus_ids(smap: SignalMap, overrides: Mapping[str, int | None] | None = None) -> dict[str, int]:
    """diagd's own IDs ([tx] and [uds] keys): the command line (``overrides``, None = not
    given) over the map, the map over the defaults."""
    ids = {**DEFAULT_TX, **DEFAULT_UDS, **smap.tx, **smap.uds}
    for k, v in (overrides or {}).items():
        if v is not None:
            ids[k] = int(v)
    return ids


__all__ = ["bus_ids", "decoder_for", "is_paired_layout", "signal_map_of"]
