"""The CAN side: the DBC, E2E protection, frame decoding into samples, log files, diagd's own
frames, bus settings and a bus that survives its back end failing. Builds on ``diagd.schema``;
knows nothing of the model, DTCs or UDS."""
