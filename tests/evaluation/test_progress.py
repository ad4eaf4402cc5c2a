"""The report's progress: one bar per section over its own planned units, never past its total.

Sums of 0.02 steps drift a hair over a total in floating point, and a section may do more (or
less) than planned; either made tqdm clamp (a ``TqdmWarning``) and the single bar's ETA mix
sections of very different cost. Here each section gets its own bar, ends exactly at its total,
and no warning is raised.
"""

from __future__ import annotations

import io
import re
import warnings

import pytest

pytest.importorskip("tqdm")


def test_one_bar_per_section_each_ending_at_its_total_without_a_tqdm_warning():
    from tqdm import TqdmWarning

    from a4d_edge.evaluation.context import Progress

    out = io.StringIO()
    p = Progress(6.0, True, stages=3, file=out)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TqdmWarning)
        p.stage("1. Accuracy by setting (Table 1)", 1 + 16 * 0.02)
        p.step(1.0, "without liftable")
        for _ in range(16):
            p.step(0.02)  # 16 × 0.02 in floats is over 0.32
        assert p.bar.n <= p.bar.total
        p.step(3.0, "more than planned")  # clamped: the bar never goes past its section's total
        assert p.bar.n == p.bar.total
        p.stage("2. Label noise", 2.0)  # the first bar is finished and closed by the next stage
        p.step(1.0, "0 % noise")
        assert p.bar.n == 1.0
        p.stage("3. Export fidelity", 0.3)  # a section that never steps: elapsed time, no made-up ETA
        p.note("graph fp16")
        p.end_stage()
        p.close()
    text = out.getvalue()
    assert "report 1/3: Accuracy by setting" in text and "report 2/3: Label noise" in text
    assert "report 3/3: Export fidelity" in text and "clamping" not in text
    finals = re.findall(r"(report \d/3: [^:]+): 100%", text)
    assert {f.split(":")[0] for f in finals} == {"report 1/3", "report 2/3", "report 3/3"}, text
    assert abs(p.done - (1.32 + 2.0 + 0.3)) < 1e-9


def test_without_a_section_steps_still_count():
    from a4d_edge.evaluation.context import Progress

    p = Progress()  # what a section computed on its own (outside run_report) gets
    p.step(1.0)
    p.step(0.02, "fit")
    p.close()
    assert p.done == pytest.approx(1.02)
