"""Models shipped with diagd: ``default.npz`` and its ``default.json`` (rebuilt by ``python -m diagd.build_default_model``)."""
