"""A module's logger whose ``logging`` import waits for the first message.

``logging`` costs a replay's start-up 3.9-4.6 ms by ``-X importtime`` (it brings ``threading``, ``traceback``,
``string``) and a replay without a problem logs nothing. ``LazyLogger(__name__)`` stands where
``logging.getLogger(__name__)`` stood: each attribute (``warning``, ``debug``, ...) is the
real logger's, so handlers, levels and pytest's ``caplog`` see the same named logger."""

from __future__ import annotations

from typing import Any


class LazyLogger:
    """``logging.getLogger(name)``, looked up when a method is first used."""

    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        self.name = name

    def __getattr__(self, attr: str) -> Any:
        import logging

        return getattr(logging.getLogger(self.name), attr)
