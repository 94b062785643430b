"""The virtual engine ECU: a Hendricks mean value engine model with fault injection on CAN.

Modules: ``mvem`` (the model, pure numerics), ``scenario`` (TOML scenarios, built-ins),
``simulate`` (excitation, faults, sensors -> SimResult), ``frames`` (SimResult -> CAN frames per
dbc/engine.dbc), ``record`` (frames to log files), ``broadcast`` (frames on a live bus),
``cli`` (the ``virtual-ecu`` command).
"""
