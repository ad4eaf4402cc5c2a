"""Benchmarks of the runtime: ``a4d-edge bench runtime``, ``cameras``, ``decode`` and ``dedup``.

Figures printed on demand, never timed tests. Each bench runs the robot's own code
(``a4d_edge.runtime`` as a process on loopback, or its engine, intake and forwarder in
process); nothing of the runtime imports this package.
"""
