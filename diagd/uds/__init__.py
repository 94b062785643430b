"""The diagnostic server: UDS (ISO 14229-1) and OBD-II (SAE J1979) services over ISO-TP, and
SecurityAccess. Serves the DTC memory below it; knows nothing of how verdicts are made."""
