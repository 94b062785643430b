"""diagd: engine air-path fault diagnosis on the CAN bus."""

__version__ = "0.1.0"
