"""The runtime that wires the layers below: one diagnosis session (frames in, verdicts, DTC
changes, events and DIAG frames out), the live daemon, log replay, the event log, the trace and
calibration settings applied to the running diagnoser."""
