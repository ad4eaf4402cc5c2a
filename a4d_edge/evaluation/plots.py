"""The report's figures, drawn from ``results.json`` alone (so they can be redrawn without rerunning).

Every axis says what it measures and in what unit; the paper's points are black stars.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

PAPER_STYLE = {"marker": "*", "color": "black", "markersize": 12, "linestyle": "none"}
LETTERS = ("A", "B", "C", "D")
SPLIT = {"A": "test_A", "B": "test_B", "C": "test_C", "D": "test_D"}


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    _plt().close(fig)
    return path.name


def settings_plot(s: dict, path: Path, cite: str, synthetic: str) -> str:
    plt = _plt()
    rows = s["rows"]
    fig, ax = plt.subplots(figsize=(11, 4.8))
    width = 0.8 / max(1, len(rows) + 1)
    x = np.arange(len(LETTERS))
    zs_row = "zero-shot (init)" if any(r["name"] == "zero-shot (init)" for r in rows) else "zero-shot (untrained)"
    for i, row in enumerate(rows):
        vals = [row["splits"].get(SPLIT[c], {}).get("accuracy") for c in LETTERS]
        ax.bar(x + i * width, [v if v is not None else 0 for v in vals], width, label=row["name"])
        prow = s["paper_row"].get("zero-shot (init)" if row["name"] == zs_row else row["name"])
        if prow:
            ax.plot(x + i * width, [s["paper"][prow][c] for c in LETTERS], **PAPER_STYLE)
    const = [s["constant"].get(SPLIT[c], {}).get("accuracy") for c in LETTERS]
    ax.bar(x + len(rows) * width, [v or 0 for v in const], width, label="best constant guess", color="lightgrey")
    ax.plot([], [], label=f"{cite} (same row)", **PAPER_STYLE)
    ax.set_xticks(x + width * len(rows) / 2)
    ax.set_xticklabels([f"{c}\n" + s["settings"][SPLIT[c]].split(": ")[1].replace(" × ", " ×\n") for c in LETTERS],
                       fontsize=8)
    ax.set_ylabel("accuracy (fraction of decisions correct)")
    ax.set_ylim(0, 1)
    ax.set_title(f"Accuracy by setting{synthetic}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def per_affordance_plot(s: dict, path: Path, cite: str, synthetic: str) -> str:
    plt = _plt()
    names = list(s["per_affordance"])
    fig, ax = plt.subplots(figsize=(10.5, 4))
    x = np.arange(len(names))
    ax.bar(x - 0.2, [s["per_affordance"][n]["accuracy"] or 0 for n in names], 0.4, label="A4D loss (this report)")
    ax.bar(x + 0.2, [s["per_affordance"][n]["zero_shot"] or 0 for n in names], 0.4,
           label=f"zero-shot ({s['zero_shot_of']})", color="lightgrey")
    pts = [(i, s["paper"]["A4D"][n]) for i, n in enumerate(names) if n in s["paper"]["A4D"]]
    if pts:
        ax.plot([p[0] - 0.2 for p in pts], [p[1] for p in pts], label=f"{cite}, A4D", **PAPER_STYLE)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=30, fontsize=8)
    ax.set_ylabel("accuracy on the 20 % held-out images")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"Per-affordance accuracy, 80/20 image-level split{synthetic}")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the axes: it never covers a bar
    return _save(fig, path)


def acquisition_plot(s: dict, path: Path, cite: str, synthetic: str) -> str:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for learner, pts in s["curve"].items():
        ks = sorted(pts, key=int)
        xs = [max(int(k), 0.5) for k in ks]  # 0 labels drawn at 0.5 on the log axis
        acc = [pts[k]["accuracy"] for k in ks]
        sd = [pts[k]["accuracy_sd_affordances"] or 0 for k in ks]
        a1.errorbar(xs, acc, yerr=sd, marker="o", capsize=3, label=f"{learner} learner")
        a2.plot(xs, [pts[k]["earlier"] for k in ks], marker="o", label=f"{learner} learner")
    any_curve: dict = next(iter(s["curve"].values()), {})
    if any_curve:
        ks = sorted(any_curve, key=int)
        a1.plot([max(int(k), 0.5) for k in ks], [any_curve[k]["constant"] for k in ks], "--", color="grey",
                label="best constant guess")
    a1.plot([max(p[0], 0.5) for p in s["paper"]["points"]], [p[1] for p in s["paper"]["points"]],
            label=cite, **PAPER_STYLE)
    for ax in (a1, a2):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("labelled crops of the new affordance (0 drawn at ½)")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    a1.set_ylabel("accuracy of the new affordance")
    a1.set_title(f"New affordance (leave-one-out){synthetic}")
    a2.set_ylabel("mean accuracy of the earlier affordances")
    a2.set_title("Earlier affordances after the update")
    return _save(fig, path)


def noise_plot(s: dict, path: Path, cite: str, synthetic: str) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    xs = [r["noise_percent"] for r in s["rows"]]
    for key, lab in (("test_A", "A: seen classes"), ("test_C", "C: unseen classes")):
        ys = [r[key].get("accuracy") for r in s["rows"]]
        ax.plot(xs, ys, marker="o", label=lab)
    ax.axvline(s["paper"]["marginal_up_to"], color="black", linestyle=":",
               label=f"{cite}: marginal loss up to {s['paper']['marginal_up_to']} %")
    ax.set_xlabel("training labels flipped (%)")
    ax.set_ylabel("accuracy on clean test labels")
    ax.set_ylim(0, 1)
    ax.set_title(f"Label noise{synthetic}")
    ax.legend(fontsize=8)
    return _save(fig, path)


def incremental_plot(s: dict, path: Path, cite: str, synthetic: str) -> str:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for i, (strategy, rounds) in enumerate(s["strategies"].items()):
        color = f"C{i}"
        a1.plot([r["round"] for r in rounds], [r["seed_accuracy"] for r in rounds], marker="o", color=color,
                label=strategy)
        a2.plot([r["round"] for r in rounds[1:]], [r["new_accuracy"] for r in rounds[1:]], marker="o", color=color,
                label=strategy)
        ps = s["paper"].get(strategy)
        if ps:
            a1.plot(range(len(ps["seed"])), ps["seed"], linestyle="--", color=color, alpha=0.6)
            a2.plot(range(1, len(ps["new"])), ps["new"][1:], linestyle="--", color=color, alpha=0.6)
    a1.plot([], [], linestyle="--", color="grey", label=f"{cite} (dashed)")
    n_rounds = max((len(r) for r in s["strategies"].values()), default=1)
    for ax in (a1, a2):
        ax.set_xticks(range(n_rounds))
        ax.set_xlabel("round (one affordance added per round)")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    a1.set_ylabel("mean accuracy of the seed affordances")
    a1.set_title(f"Forgetting{synthetic}")
    a2.set_ylabel("accuracy of the affordance added")
    a2.set_title("Acquisition")
    return _save(fig, path)


def reliability_plot(s: dict, path: Path, synthetic: str) -> str:
    plt = _plt()
    keys = [k for k in ("A", "C") if k in s["splits"]]
    fig, axes = plt.subplots(1, max(1, len(keys)), figsize=(5 * max(1, len(keys)), 4.5), squeeze=False)
    for ax, k in zip(axes[0], keys, strict=False):
        rel = s["splits"][k]["reliability"]
        for name, lab in (("before", "raw score r"), ("after", "calibrated η")):
            rows = rel[name]["rows"]
            ax.plot([r["mean_pred"] for r in rows], [r["freq"] for r in rows], marker="o",
                    label=f"{lab} (ECE {rel[name]['ece']:.3f})")
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfectly calibrated")
        ax.set_xlabel("predicted probability of the affordance")
        ax.set_ylabel("observed frequency (fraction positive)")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_title(f"Reliability, setting {k}{synthetic}")
        ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def risk_coverage_plot(s: dict, path: Path, synthetic: str) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for k in ("A", "C"):
        if k not in s["splits"]:
            continue
        for by, style in (("eta", "-"), ("lambda", "--")):
            rc = s["splits"][k]["risk_coverage"][by]
            lab = "|η − ½|" if by == "eta" else "|λ − ½|"
            ax.plot(rc["coverage"], rc["risk"], style, label=f"{k}, ranked by {lab} (AURC {rc['aurc']:.3f})")
    ax.set_xlabel("coverage (fraction of predictions kept, most confident first)")
    ax.set_ylabel("risk (error rate of the kept predictions)")
    ax.set_xlim(0, 1)
    ax.set_ylim(bottom=0)
    ax.set_title(f"Risk–coverage{synthetic}")
    ax.legend(fontsize=8)
    return _save(fig, path)


def fallback_plot(s: dict, path: Path, cite: str, synthetic: str) -> str:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for k in ("A", "C"):
        if k not in s["splits"]:
            continue
        for by, style in (("eta", "-"), ("lambda", "--")):
            fb = s["splits"][k]["fallback"][by]
            lab = "|η − ½|" if by == "eta" else "|λ − ½|"
            a1.plot([c["deferred"] for c in fb], [c["accuracy"] for c in fb], style, label=f"{k}, by {lab}")
        ts = s["splits"][k]["tau_sweep"]
        a2.plot([t["tau"] for t in ts], [t["deferred"] for t in ts], marker="o", label=f"{k}: fraction sent")
        a2.plot([t["tau"] for t in ts], [t["accuracy"] for t in ts], marker="s", linestyle=":",
                label=f"{k}: accuracy with the oracle")
    p = s["paper"]
    a1.plot([p["C"]["deferred_below"]], [p["C"]["accuracy"]], label=f"{cite}, C (unseen classes)", **PAPER_STYLE)
    a1.plot([p["A"]["deferred"]], [p["A"]["accuracy"]], marker="P", color="black", markersize=10, linestyle="none",
            label=f"{cite}, A (seen classes)")
    a1.set_xlabel("fraction of predictions sent to the oracle (least certain first)")
    a1.set_ylabel("accuracy of all predictions, oracle answers included")
    a1.set_ylim(top=1.0)
    a1.set_title(f"Uncertainty-guided fallback{synthetic}")
    a1.legend(fontsize=7)
    a2.set_xlabel("τ (uncertain when τ < η < 1 − τ)")
    a2.set_ylabel("fraction (sent / accuracy)")
    a2.set_ylim(0, 1)
    a2.set_title("τ sweep")
    a2.legend(fontsize=7)
    return _save(fig, path)


def conformal_plot(s: dict, path: Path, synthetic: str) -> str:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for k, marker in (("A", "o"), ("C", "s")):
        xs, ys, lo, hi = [], [], [], []
        for a in s["alphas"]:
            lv = s["levels"][str(a)]["splits"].get(k)
            if not lv:
                continue
            xs.append(lv["target"])
            ys.append(lv["coverage"])
            lo.append(lv["coverage"] - lv["predicted_interval"][0])
            hi.append(lv["predicted_interval"][1] - lv["coverage"])
        if xs:
            a1.errorbar(xs, ys, yerr=[np.maximum(lo, 0), np.maximum(hi, 0)], marker=marker, linestyle="none",
                        capsize=4, label=f"setting {k} (bars: 95 % interval split conformal allows)")
        pts = [(s["levels"][str(a)]["splits"][k]["deferred"], s["levels"][str(a)]["splits"][k]["accuracy_kept"],
                s["levels"][str(a)]["splits"][k]["isotonic_matched"]["accuracy_kept"])
               for a in s["alphas"] if k in s["levels"][str(a)]["splits"]]
        if pts:
            a2.plot([p[0] for p in pts], [p[1] for p in pts], marker=marker, label=f"{k}: conformal")
            a2.plot([p[0] for p in pts], [p[2] for p in pts], marker=marker, linestyle="--",
                    label=f"{k}: isotonic, same fraction")
    lim = [1 - max(s["alphas"]) - 0.05, 1.0]
    a1.plot(lim, lim, "k--", lw=1, label="coverage = 1 − α")
    a1.set_xlabel("promised coverage 1 − α")
    a1.set_ylabel("empirical coverage on the test split")
    a1.set_title(f"Conformal coverage{synthetic}")
    a1.legend(fontsize=7)
    a2.set_xlabel("fraction deferred (conformal set holds both labels)")
    a2.set_ylabel("accuracy of the predictions kept")
    a2.set_title("Deferral: conformal vs isotonic")
    a2.legend(fontsize=7)
    return _save(fig, path)


PLOTS: dict[str, tuple[str, Callable[..., str], bool]] = {
    # section: (file, function, takes the citation)
    "settings": ("settings.png", settings_plot, True),
    "per_affordance": ("per_affordance.png", per_affordance_plot, True),
    "acquisition": ("acquisition.png", acquisition_plot, True),
    "noise": ("noise.png", noise_plot, True),
    "incremental": ("incremental.png", incremental_plot, True),
}


def draw_all(results: dict, out: Path, cite: str) -> dict[str, list[str]]:
    """Every figure of the sections present; returns section → file names."""
    synthetic = " (synthetic world)" if results["meta"]["dataset"].get("synthetic") else ""
    sec = results["sections"]
    files: dict[str, list[str]] = {}
    for name, (fname, fn, cites) in PLOTS.items():
        if name in sec and not sec[name].get("skipped"):
            args = (cite, synthetic) if cites else (synthetic,)
            files[name] = [fn(sec[name], out / fname, *args)]
    if "uncertainty" in sec and sec["uncertainty"].get("splits"):
        u = sec["uncertainty"]
        files["uncertainty"] = [reliability_plot(u, out / "reliability.png", synthetic),
                                risk_coverage_plot(u, out / "risk_coverage.png", synthetic),
                                fallback_plot(u, out / "fallback.png", cite, synthetic)]
    if "conformal" in sec and sec["conformal"].get("levels"):
        files["conformal"] = [conformal_plot(sec["conformal"], out / "conformal.png", synthetic)]
    return files
