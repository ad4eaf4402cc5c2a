"""Root of the tests: every fixture in :mod:`helpers.fixtures`; no test ever reaches a hub."""

import os

pytest_plugins = ["helpers.fixtures", "helpers.postgres"]

# Tests must never reach a hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
