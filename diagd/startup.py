"""A command's start-up without the cyclic garbage collector.

Start-up makes objects that live as long as the process: numpy's and diagd's modules, their
classes (each dataclass's generated methods), the model's arrays. The collector, triggered
every 700 allocations, walks them again and again while they are made and finds no garbage:
a tenth to a sixth of a short replay's time (docs/benchmarks.md). `hold()` holds it off from
the command line's parse until the command says its start-up is over (`ready()`); after that it
runs as before, so the work itself (a long replay, the daemon's hours) is collected as ever.

``freeze``: at `ready()` the objects made so far move to the collector's permanent generation
(`gc.freeze`), so its full passes during the work do not walk them either. Only for the
program itself: a process that calls the command line in a loop (tests) would keep its
uncollected garbage of earlier calls frozen.
"""

from __future__ import annotations

import gc

# [held by us, freeze at ready]: hold() disables the collector only when it was enabled
_state = [False, False]


def hold(*, freeze: bool = False) -> None:
    """Pause the collector until `ready()` (a no-op when it is already off)."""
    if gc.isenabled():
        gc.disable()
        _state[:] = [True, freeze]


def ready() -> None:
    """Start-up is over: the collector runs again (if `hold` paused it; else nothing)."""
    held, freeze = _state
    if held:
        _state[:] = [False, False]
        if freeze:
            gc.freeze()
        gc.enable()


def held() -> bool:
    """True between `hold()` and `ready()`."""
    return _state[0]


__all__ = ["held", "hold", "ready"]
