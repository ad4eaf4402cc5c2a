"""The discovery peer: uncertain crops in, labels and new axes learned, signed bundles out.

Workstation side (torch allowed in the learners, imported lazily). The modules:
``store`` (SQLite, crash-safe), ``oracles`` (simulator, VLM, human behind one interface),
``vocab`` (naming rules, synonyms, antonyms), ``learn`` (text and prototype learners, the
gate), ``peer`` (the Zenoh process), ``config`` (dataclasses loaded from TOML).
See ``docs/discovery.md``.
"""
