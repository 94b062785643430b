"""Diagnosis numerics: RBF networks, RLS, the free-running engine model, residual detection,
fault classification, training, scoring and model files. numpy and scipy only: nothing here
knows of CAN, DTCs or UDS (``tests/diagnosis/test_layers.py`` proves it)."""
