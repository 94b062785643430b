"""The diagnostic server: UDS (ISO 14229-1) and OBD-II (SAE J1979) services over ISO-TP, and
SecurityAccess. Serves the DTC memory below it; knows nothing of how verdicts are made.

Modules: `constants` (SIDs, NRCs, sessions, `Nrc`), `access` (which service in which session, at
which security level), `codecs` (DID codecs and the DID table), `config` (`UdsConfig`, `Reply`,
`HandlerStats`), `ports` (what it needs of the rest of diagd, `EcuControl` among them),
`handler` (`UdsHandler`, no I/O) with `services_dtc`, `services_data`, `services_ecu` (0x11,
0x28, 0x85) and `routines` (0x31), `transport` (ISO-TP, the one receive path), `server`
(`UdsServer` on the bus, daemon glue), `tester` (the udsoncan side), `security` (seed and key,
the persisted lockout, the secret file) and `docs` (the generated tables of docs/uds.md)."""
