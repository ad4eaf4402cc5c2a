"""The discovery peer: uncertain crops in, labels and new axes learned, signed bundles out.

Workstation side (torch allowed in the learners, imported lazily). The modules:
``store`` (SQLite, crash-safe), ``oracles`` (simulator, VLM, human behind one interface),
``vocab`` (naming rules, synonyms, antonyms), ``learn`` (the learn pipeline: learner,
cross-fitted evidence, calibration, gate; the learners themselves are ``a4d_edge.learning``),
``gate`` (the verdict and its bounds), ``fewshot`` (``a4d-edge fewshot`` and ``probe``),
``loops`` (``a4d-edge eval loops``: the peer in process, judged on objects it never labelled),
``peer`` (the Zenoh process), ``config`` (dataclasses loaded from TOML).
See ``docs/discovery.md``.
"""
