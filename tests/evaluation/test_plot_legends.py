"""Report figures keep their legend off the bars: the legend's box lies outside the axes."""

from __future__ import annotations

import pytest

pytest.importorskip("matplotlib")

from a4d_edge.evaluation import plots


def test_per_affordance_legend_covers_no_bar(tmp_path, monkeypatch):
    names = ["graspable", "movable", "stackable", "supportable", "liftable", "rollable", "openable"]
    s = {"per_affordance": {n: {"accuracy": 0.9, "zero_shot": 0.3} for n in names}, "zero_shot_of": "init",
         "paper": {"A4D": {n: 0.97 for n in names}}}
    kept = {}
    save = plots._save

    def keep(fig, path):
        fig.canvas.draw()
        kept["ax"] = fig.axes[0].get_window_extent()
        kept["legend"] = fig.axes[0].get_legend().get_window_extent()
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    assert plots.per_affordance_plot(s, tmp_path / "per_affordance.png", "paper", "") == "per_affordance.png"
    assert (tmp_path / "per_affordance.png").stat().st_size > 0
    ax, legend = kept["ax"], kept["legend"]
    assert legend.x0 >= ax.x1 or legend.y0 >= ax.y1 or legend.y1 <= ax.y0, (ax, legend)
