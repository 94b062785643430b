"""DTC memory: the ISO 14229-1 status byte, AUTOSAR DEM-style debouncing, freeze frames and the
persistent SQLite store. Consumes verdicts (``diagd.schema.Verdict``), not frames."""
