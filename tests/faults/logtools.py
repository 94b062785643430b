"""Helpers of the fault-injection tests: candump logs as frame lists, glitches written into them
with valid E2E CRCs, and one log replayed both ways (bulk and frame by frame) through a session.

A frame is ``(time_s, channel, frame_id, data)``; :func:`with_counter` rewrites a frame's alive
counter and its CRC as the ECU would have sent them, so the decoder's checks all pass and only
the counter's story is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

from diagd.can.dbc import AIRPATH_ID, e2e_profiles, load_database
from diagd.can.decoder import FrameDecoder
from diagd.diagnosis.pipeline import Diagnoser
from diagd.dtc.manager import DtcManager
from diagd.runtime.bulk_replay import replay_batch
from diagd.runtime.events import EventLog
from diagd.runtime.replay import replay
from diagd.runtime.session import DiagSession
from virtual_ecu.record import record
from virtual_ecu.scenario import load_scenario

Frame = tuple[float, str, int, bytes]
_PROFILES = e2e_profiles(load_database())


def recorded(path: Path, scenario: str = "healthy", seed: int = 21, start: float = 1.7e9) -> Path:
    """A virtual ECU recording (the ``virtual-ecu record`` log) at ``path``."""
    record(load_scenario(scenario).with_seed(seed), path, start_time=start)
    return path


def read(path: Path) -> list[Frame]:
    out = []
    for line in path.read_text().splitlines():
        ts, ch, fr = line.split()
        fid, data = fr.split("#")
        out.append((float(ts[1:-1]), ch, int(fid, 16), bytes.fromhex(data)))
    return out


def write(path: Path, frames: list[Frame]) -> Path:
    path.write_text(
        "".join(f"({t:.6f}) {ch} {fid:03X}#{data.hex().upper()}\n" for t, ch, fid, data in frames)
    )
    return path


def samples(frames: list[Frame]) -> list[list[Frame]]:
    """The frames in pairs, one sample each (a recording's ECM_AirPath, ECM_Actuation)."""
    assert all(f[2] == AIRPATH_ID for f in frames[::2])
    return [frames[i : i + 2] for i in range(0, len(frames), 2)]


def counter(frame: Frame) -> int:
    return frame[3][1] & 0x0F


def with_counter(frame: Frame, c: int) -> Frame:
    """The frame with alive counter c (mod 16) and the CRC that goes with it."""
    t, ch, fid, data = frame
    return (t, ch, fid, _PROFILES[fid].protect(data, c & 0x0F))


def shifted(frame: Frame, dt: float) -> Frame:
    return (frame[0] + dt, *frame[1:])


def interleaved(*logs: list[Frame]) -> list[Frame]:
    """Frames of several senders on one bus: in time order (stable: ties keep their order)."""
    return sorted((f for log in logs for f in log), key=lambda f: f[0])


def replay_both(log: Path, tmp_path: Path) -> dict[str, dict]:
    """``log`` replayed in bulk and frame by frame, each through a fresh session with the
    shipped model: per mode the DTC records ``{code: (status, occurrence, fdc)}``, the events
    (bad-frame summaries left out), the decoder's counters, the diagnosed samples and the bad
    lines."""
    out = {}
    for mode, fn in (("bulk", replay_batch), ("stream", replay)):
        ev = tmp_path / f"{log.stem}-{mode}.jsonl"
        ev.unlink(missing_ok=True)
        events = EventLog(ev)
        s = DiagSession(
            decoder=FrameDecoder(), diagnoser=Diagnoser.from_file(), dtc=DtcManager(), events=events
        )
        s.dtc.start_operation_cycle(0.0)
        summary = fn([log], s)
        events.close()
        evs = [json.loads(x) for x in ev.read_text().splitlines()]
        out[mode] = {
            "dtcs": {r.code: (r.status, r.occurrence, r.fdc) for r in s.dtc.records()},
            "events": [e for e in evs if e["event"] != "bad_frames"],
            "decoder": summary.decoder,
            "samples": summary.samples,
            "bad_lines": summary.bad_lines,
        }
    return out


def engine_dtcs(result: dict) -> set[str]:
    """The P-codes that are pending or confirmed (status bits 2, 3)."""
    return {c for c, (st, _, _) in result["dtcs"].items() if c.startswith("P") and st & 0x0C}


def confirmed(result: dict, code: str) -> bool:
    return bool(result["dtcs"].get(code, (0,))[0] & 0x08)


def same_both_ways(res: dict) -> None:
    """Bulk and frame-by-frame replay agree: DTC records and the events' kinds and times."""
    assert res["bulk"]["dtcs"] == res["stream"]["dtcs"]
    key = lambda e: (e["event"], e["time_s"], e.get("code"), tuple(e.get("what", ())))  # noqa: E731
    assert [key(e) for e in res["bulk"]["events"]] == [key(e) for e in res["stream"]["events"]]
