"""`diagd` with no subcommand: the daemon on a live bus."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    bus = parser.add_argument_group("bus (python-can; also CAN_INTERFACE/CAN_CHANNEL/~/.canrc)")
    bus.add_argument("--interface", "-i", help="python-can interface (default: socketcan)")
    bus.add_argument("--channel", "-c", help="channel (default: vcan0 for socketcan)")
    bus.add_argument("--bitrate", type=int, help="bit rate, for interfaces that set it")


def run(args: argparse.Namespace) -> int:
    print("diagd: the live daemon is not built yet (issue 4)", file=sys.stderr)
    return 2
