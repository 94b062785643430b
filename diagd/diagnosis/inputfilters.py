"""Low-passed inputs for the engine model: what the fuel film does to the fuel command.

The fuel the cylinders burn is the injected fuel through the port-wall film (a lag of 0.05 to
1.5 s, docs/engine-model.md), and engine speed follows what they burn; a regressor of the
last one or two commands cannot hold that lag. A low-passed copy of an input can:
``f(k) = a f(k-1) + (1 - a) u_j(k)``, ``a = exp(-1 / tau)`` with the time constant ``tau`` in
samples, started at ``u_j`` (as if the engine had sat at that input). It is a function of the
inputs alone, so the model stays independent of the measured outputs.

``ModelConfig.u_filters`` lists them as ``(input index, tau in samples)``; they are the model's
inputs after ``INPUTS`` (index ``len(INPUTS) + i``), in scaled units like the inputs they
filter. Numerics only: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

TAU_MAX_SAMPLES = 1000.0  # 20 s at 50 Hz: longer than any film or sensor lag
# Each block of the closed form below multiplies by a^-k up to e^BLOCK_EXP (3,000): round-off
# stays near 1e-13 of the inputs' scale however long the run.
BLOCK_EXP = 8.0


def coefficients(filters: Sequence[tuple[int, float]]) -> tuple[float, ...]:
    """``a = exp(-1 / tau)`` of each filter."""
    return tuple(math.exp(-1.0 / float(tau)) for _, tau in filters)


def augment(
    us: np.ndarray,
    filters: Sequence[tuple[int, float]],
    prev: Sequence[float] | np.ndarray | None = None,
) -> np.ndarray:
    """Scaled inputs ``us`` (N, n) with each filter's column appended: (N, n + len(filters)).

    ``prev``: each filter's value before the first row (None: started at the first row's
    input). The same numbers as the recursion row by row (``FreeRunner.step``), to round-off
    (~1e-15)."""
    us = np.asarray(us, dtype=float)
    if not filters:
        return us
    n = len(us)
    out = np.empty((n, us.shape[1] + len(filters)))
    out[:, : us.shape[1]] = us
    if n == 0:
        return out
    for i, ((j, tau), a) in enumerate(zip(filters, coefficients(filters), strict=True)):
        x = us[:, j]
        f = float(x[0]) if prev is None else float(prev[i])
        col = out[:, us.shape[1] + i]
        # f(k) = a^(k+1) f(-1) + (1 - a) sum_{m <= k} a^(k-m) x(m), a block at a time
        block = max(1, int(BLOCK_EXP * float(tau)))
        powers = a ** np.arange(min(block, n) + 1)
        inv = 1.0 / powers[:-1]
        for s in range(0, n, block):
            e = min(s + block, n)
            m = e - s
            acc = np.cumsum(x[s:e] * inv[:m])
            col[s:e] = powers[1 : m + 1] * f + (1.0 - a) * powers[:m] * acc
            f = float(col[e - 1])
    return out


__all__ = ["TAU_MAX_SAMPLES", "augment", "coefficients"]
