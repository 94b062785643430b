"""Which service is allowed in which diagnostic session and at which security level: the one table
the handler checks (NRC 0x7F, 0x7E, 0x33) and `diagd.uds.docs` renders into docs/uds.md.

`SERVICES` has one row per service ID: the sessions it is served in (NRC 0x7F elsewhere),
sub-functions that are restricted to fewer sessions (NRC 0x7E elsewhere) and whether it needs
SecurityAccess unlocked (NRC 0x33 while locked). `ROUTINES` does the same for the RoutineControl
(0x31) routine identifiers. Nothing here does I/O or knows the services' code.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from diagd.uds.constants import (
    DEFAULT_SESSION,
    EXTENDED_SESSION,
    OBD_CLEAR_DTCS,
    OBD_CURRENT_DATA,
    OBD_PENDING_DTCS,
    OBD_STORED_DTCS,
    PROGRAMMING_SESSION,
    SESSION_NAMES,
    SID_CLEAR_DIAGNOSTIC_INFORMATION,
    SID_COMMUNICATION_CONTROL,
    SID_CONTROL_DTC_SETTING,
    SID_DIAGNOSTIC_SESSION_CONTROL,
    SID_ECU_RESET,
    SID_READ_DATA_BY_IDENTIFIER,
    SID_READ_DTC_INFORMATION,
    SID_ROUTINE_CONTROL,
    SID_SECURITY_ACCESS,
    SID_TESTER_PRESENT,
    SID_WRITE_DATA_BY_IDENTIFIER,
)

ALL = frozenset({DEFAULT_SESSION, PROGRAMMING_SESSION, EXTENDED_SESSION})
NON_DEFAULT = frozenset({PROGRAMMING_SESSION, EXTENDED_SESSION})
EXTENDED_ONLY = frozenset({EXTENDED_SESSION})
DIAGNOSTIC = frozenset({DEFAULT_SESSION, EXTENDED_SESSION})  # not in programming

ROUTINE_SELF_TEST = 0xF000
ROUTINE_RESTART_MODEL = 0xF001


@dataclass(frozen=True)
class ServiceAccess:
    """One service: where it is served and what it needs."""

    sid: int
    name: str
    sessions: frozenset[int]
    unlock: bool = False  # SecurityAccess must be unlocked (checked where ISO 14229-1 says)
    subfunction_sessions: Mapping[int, frozenset[int]] = field(default_factory=dict)
    note: str = ""  # for docs/uds.md


@dataclass(frozen=True)
class RoutineAccess:
    """One RoutineControl routine: which control types it offers and whether it needs unlock."""

    rid: int
    name: str
    control_types: frozenset[int]  # 0x01 start, 0x02 stop, 0x03 requestResults
    unlock: bool = False
    note: str = ""


SERVICES: tuple[ServiceAccess, ...] = (
    ServiceAccess(
        SID_DIAGNOSTIC_SESSION_CONTROL,
        "DiagnosticSessionControl",
        ALL,
        subfunction_sessions={
            PROGRAMMING_SESSION: NON_DEFAULT,  # programming only from extended (or itself)
            EXTENDED_SESSION: DIAGNOSTIC,  # programming is left to default (0x01 or a reset)
        },
        note="0x02 only from extended or programming, 0x03 not from programming: NRC 0x7E",
    ),
    ServiceAccess(SID_ECU_RESET, "ECUReset", ALL),
    ServiceAccess(SID_CLEAR_DIAGNOSTIC_INFORMATION, "ClearDiagnosticInformation", DIAGNOSTIC),
    ServiceAccess(SID_READ_DTC_INFORMATION, "ReadDTCInformation", DIAGNOSTIC),
    ServiceAccess(SID_READ_DATA_BY_IDENTIFIER, "ReadDataByIdentifier", ALL),
    ServiceAccess(SID_SECURITY_ACCESS, "SecurityAccess", NON_DEFAULT),
    ServiceAccess(SID_COMMUNICATION_CONTROL, "CommunicationControl", NON_DEFAULT),
    ServiceAccess(
        SID_WRITE_DATA_BY_IDENTIFIER,
        "WriteDataByIdentifier",
        EXTENDED_ONLY,
        unlock=True,
        note="the setting DIDs",
    ),
    ServiceAccess(
        SID_ROUTINE_CONTROL, "RoutineControl", EXTENDED_ONLY, note="security per routine, below"
    ),
    ServiceAccess(SID_TESTER_PRESENT, "TesterPresent", ALL),
    ServiceAccess(SID_CONTROL_DTC_SETTING, "ControlDTCSetting", NON_DEFAULT),
    ServiceAccess(OBD_CURRENT_DATA, "OBD-II 01 current data", DIAGNOSTIC),
    ServiceAccess(OBD_STORED_DTCS, "OBD-II 03 stored DTCs", DIAGNOSTIC),
    ServiceAccess(OBD_CLEAR_DTCS, "OBD-II 04 clear", DIAGNOSTIC),
    ServiceAccess(OBD_PENDING_DTCS, "OBD-II 07 pending DTCs", DIAGNOSTIC),
)
SERVICE_BY_SID: dict[int, ServiceAccess] = {s.sid: s for s in SERVICES}

ROUTINES: tuple[RoutineAccess, ...] = (
    RoutineAccess(
        ROUTINE_SELF_TEST,
        "self-test: detectability estimate on the recent samples",
        frozenset({0x01, 0x02, 0x03}),
    ),
    RoutineAccess(
        ROUTINE_RESTART_MODEL,
        "restart the model from the measurements",
        frozenset({0x01, 0x03}),
        unlock=True,
        note="blinds detection for the warm-up, like a threshold change",
    ),
)
ROUTINE_BY_ID: dict[int, RoutineAccess] = {r.rid: r for r in ROUTINES}


def service_allowed(sid: int, session: int) -> bool:
    """Whether service ``sid`` (in `SERVICES`) is served in ``session``."""
    return session in SERVICE_BY_SID[sid].sessions


def subfunction_allowed(sid: int, sub: int, session: int) -> bool:
    """Whether sub-function ``sub`` of ``sid`` is allowed in ``session`` (NRC 0x7E if not)."""
    restricted = SERVICE_BY_SID[sid].subfunction_sessions.get(sub)
    return restricted is None or session in restricted


def _sessions_cells(sessions: frozenset[int]) -> list[str]:
    return [
        "x" if s in sessions else ""
        for s in (DEFAULT_SESSION, EXTENDED_SESSION, PROGRAMMING_SESSION)
    ]


def access_table_markdown() -> str:
    """Services x sessions x security as Markdown (the generated table of docs/uds.md)."""
    names = [SESSION_NAMES[s] for s in (DEFAULT_SESSION, EXTENDED_SESSION, PROGRAMMING_SESSION)]
    lines = [
        "| SID | service | " + " | ".join(names) + " | security | notes |",
        "|---|---|" + "---|" * len(names) + "---|---|",
    ]
    for s in SERVICES:
        cells = _sessions_cells(s.sessions)
        sec = "unlocked" if s.unlock else "-"
        lines.append(
            f"| 0x{s.sid:02X} | {s.name} | " + " | ".join(cells) + f" | {sec} | {s.note} |"
        )
    for r in ROUTINES:
        cells = _sessions_cells(SERVICE_BY_SID[SID_ROUTINE_CONTROL].sessions)
        sec = "unlocked" if r.unlock else "-"
        types = ", ".join({1: "start", 2: "stop", 3: "results"}[t] for t in sorted(r.control_types))
        note = f"{r.name} ({types})" + (f"; {r.note}" if r.note else "")
        lines.append(
            f"| 0x31 0x{r.rid:04X} | routine | " + " | ".join(cells) + f" | {sec} | {note} |"
        )
    return "\n".join(lines) + "\n"
