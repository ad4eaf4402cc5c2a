"""Shared pieces of the tests, importable as ``helpers`` (pytest's ``pythonpath = ["tests"]``).

- :mod:`helpers.fixtures` — pytest fixtures, registered for every test by ``tests/conftest.py``
  (``pytest_plugins``).
- :mod:`helpers.toy` — the committed toy fused graph and the head it was built with.
- :mod:`helpers.runtime` — frames, bundles, configs, the runtime in a subprocess, a collector.
- :mod:`helpers.camera_publisher`, :mod:`helpers.bundle_flood_peer`,
  :mod:`helpers.ros_sdk_publisher` — peers run as their own processes with
  :func:`helpers.runtime.helper_command` (``python -m helpers.<name>`` from ``tests/``).

Everything here imports only the installed package and the base install's dependencies
(plus ``tomli-w``), so the lean robot environment can use it.
"""
