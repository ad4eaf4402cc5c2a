"""The affordance world: an offline, synthetic benchmark of objects with physics labels.

pybullet (the ``sim`` extra) renders objects on the CPU and runs one physics
experiment per affordance, with the robot's limits as thresholds (see docs/design.md §7).
Everything here is synthetic and says so (``"synthetic": true`` in dataset.json).

Modules: ``catalogue`` (object types, materials, body construction), ``labels``
(physics label tests and the ``LABEL_TESTS`` registry), ``render`` (crops and
scenes), ``generate`` (dataset writer), ``camera`` (Zenoh stream), ``oracle``
(simulator oracle for discovery), ``cli`` (``a4d-edge world ...``).
pybullet is imported lazily inside the functions that need it.
"""
