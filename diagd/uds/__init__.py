"""The diagnostic server: UDS (ISO 14229-1) and OBD-II (SAE J1979) services over ISO-TP, and
SecurityAccess. Serves the DTC memory below it; knows nothing of how verdicts are made.

Modules: `constants` (SIDs, NRCs, sessions, `Nrc`), `codecs` (DID codecs and the DID table),
`config` (`UdsConfig`, `Reply`, `HandlerStats`), `ports` (what it needs of the rest of diagd),
`handler` (`UdsHandler`, no I/O) with `services_dtc` and `services_data`, `transport` (ISO-TP),
`server` (`UdsServer` on the bus, daemon glue), `tester` (the udsoncan side), `security`
(seed and key) and `docs` (the generated DID table of docs/uds.md)."""
