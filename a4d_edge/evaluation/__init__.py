"""``a4d-edge eval report``: the paper's experiments on any ``a4d.dataset/v1`` folder.

One module per section (settings, per_affordance, acquisition, noise, incremental,
uncertainty, conformal_eval, fidelity); ``context`` holds what they share (options,
dataset, trained models, embeddings, the cache keyed by inputs, progress), ``report``
runs them and writes ``results.json``, ``report.md`` and the figures (``plots``). Needs
the ``train`` extra (torch, open_clip, sklearn, matplotlib), imported only when used:
importing this package (the CLI does, to register the command) stays light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["ReportConfig", "markdown", "render", "run_report"]


def __getattr__(name: str) -> Any:
    if name == "ReportConfig":
        from .context import ReportConfig

        return ReportConfig
    if name in ("markdown", "render", "run_report"):
        from . import report

        return getattr(report, name)
    raise AttributeError(name)
