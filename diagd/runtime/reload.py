"""Swapping the running model (SIGHUP): a new diagnoser in, the DTC memory and UDS kept.

The new model file is loaded and checked by the caller, outside any lock, while the old model
keeps diagnosing; only the swap itself holds the session lock, so no frame sees half of it. What
holds the diagnoser is updated together: the session (``session.diagnoser``), the
`diagd.runtime.settings.SettingsApplier` (the calibration settings are applied afresh on top of
the new model's own values, the file's first, then those written over UDS) and the UDS server
(the setting DIDs' defaults and the model identity DIDs). The DTC memory, the operation cycle,
the UDS session and SecurityAccess state, the decoder and the timers are not touched.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from diagd.resources import default_model_path
from diagd.runtime.settings import SettingsApplier


def model_identity(model_path: str | Path | None, diagnoser: Any) -> tuple[str, str]:
    """(version text, SHA-256 of the ``.npz``) of a loaded model, as UDS and metrics show it."""
    path = Path(model_path) if model_path else default_model_path()
    npz = path.with_suffix(".npz")
    model_hash = hashlib.sha256(npz.read_bytes()).hexdigest() if npz.is_file() else ""
    version = f"{diagnoser.preset} {diagnoser.meta.get('diagd_version', '')}".strip()
    return version, model_hash


def swap_model(
    session: Any,
    diagnoser: Any,
    *,
    applier: SettingsApplier,
    layers: Sequence[Mapping[str, Any]] = (),
    uds: Any = None,
    model_version: str = "",
    model_hash: str = "",
) -> list[str]:
    """Put ``diagnoser`` in place of the session's, under the session lock; returns the
    calibration settings that could not be applied (as `SettingsApplier.apply`)."""
    with session.lock:
        session.diagnoser = diagnoser
        if hasattr(session.dtc, "sample_time_s"):  # the DTC memory counts tails in its samples
            session.dtc.sample_time_s = diagnoser.sample_time_s
        problems = applier.rebind(diagnoser, *layers)
        if uds is not None:
            uds.set_model(
                diagnoser,
                model_version=model_version,
                model_hash=model_hash,
                setting_defaults=dict(applier.current),
            )
    return problems
