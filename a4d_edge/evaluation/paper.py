"""The figures of A4D (CoRL 2026 preprint) each report section is read against.

Numbers only, with where they come from; the report cites them as "A4D (CoRL 2026
preprint)". The paper's figures are plots without data tables, so from them only the
values its text states are taken.
"""

from __future__ import annotations

CITE = "A4D (CoRL 2026 preprint)"

# Table 1: accuracy per setting, and per-affordance latency (ms).
TABLE1 = {
    "CLIP zero-shot": {"A": 0.481, "B": 0.308, "C": 0.594, "D": 0.400, "latency_ms": 21},
    "A4D frozen-text": {"A": 0.875, "B": 0.508, "C": 0.869, "D": 0.665, "latency_ms": 22},
    "A4D frozen-vision": {"A": 0.962, "B": 0.562, "C": 0.844, "D": 0.540, "latency_ms": 22},
    "A4D unfrozen": {"A": 0.942, "B": 0.608, "C": 0.863, "D": 0.605, "latency_ms": 22},
}
# which of our rows each paper row sits beside
TABLE1_ROW = {"zero-shot (init)": "CLIP zero-shot", "frozen_text": "A4D frozen-text",
              "frozen_vision": "A4D frozen-vision", "unfrozen": "A4D unfrozen"}

# Appendix table: per-affordance accuracy on an 80/20 image-level split.
PER_AFFORDANCE = {
    "A4D": {"containable": 1.000, "graspable": 0.974, "liftable": 0.974, "movable": 0.949, "openable": 1.000,
            "rollable": 1.000, "stackable": 0.974, "supportable": 0.974, "overall": 0.981},
    "Base CLIP": {"containable": 0.667, "graspable": 0.538, "liftable": 0.462, "movable": 0.564,
                  "openable": 0.436, "rollable": 0.205, "stackable": 0.538, "supportable": 0.564, "overall": 0.497},
}

# Leave-one-out acquisition (text of the acquisition section): held-out affordance accuracy.
ACQUISITION = {"points": [[0, 0.70], [16, 0.92]],
               "text": "about 70 % with no labels, over 92 % with 16, saturating there; 16-label updates forget "
                       "prior affordances far less than 128-label ones"}

# Label noise: degrades only marginally from 0 % to 15 % (no values printed).
NOISE = {"marginal_up_to": 15, "text": "marginal accuracy loss from 0 % to 15 % flipped labels (GPT-5.4's error)"}

# Incremental learning (appendix table): seed accuracy and new-affordance accuracy per round.
INCREMENTAL = {
    "seed_affordances": ["liftable", "containable", "stackable", "openable", "rollable"],
    "added": ["graspable", "movable", "supportable"],
    "all": {"seed": [0.985, 0.810, 0.718, 0.579], "new": [None, 0.897, 0.949, 0.897]},
    "5-shot": {"seed": [0.985, 0.969, 0.944, 0.846], "new": [None, 0.897, 0.897, 0.692]},
    "10-shot": {"seed": [0.985, 0.979, 0.856, 0.800], "new": [None, 0.949, 0.744, 0.821]},
}

# Uncertainty-guided fallback (oracle on the uncertain cases).
FALLBACK = {"C": {"accuracy": 0.93, "deferred_below": 0.20,
                  "text": "93 % accuracy with under 20 % sent (unseen classes)"},
            "A": {"accuracy": 0.971, "deferred": 0.20, "text": "97.1 % at 20 % sent (seen classes)"}}
