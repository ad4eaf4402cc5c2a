"""``a4d-edge eval report``: run the sections, keep every number in ``results.json``, write ``report.md``.

``report.md`` and the PNGs are drawn from ``results.json`` alone (:func:`render`), so a
reader can recompute every table from the JSON, and the figures can be redrawn without
running anything again.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from ..fsutil import atomic_write_text
from . import acquisition, conformal_eval, fidelity, incremental, noise, paper, per_affordance, settings, uncertainty
from .context import SECTIONS, VARIANTS, Context, Progress, ReportConfig, _json_default, seen_lists

log = logging.getLogger("a4d_edge.evaluation")

FORMAT = "a4d.eval_report/v1"
RUNNERS = {"settings": settings.run, "per_affordance": per_affordance.run, "acquisition": acquisition.run,
           "noise": noise.run, "incremental": incremental.run, "uncertainty": uncertainty.run,
           "conformal": conformal_eval.run, "fidelity": fidelity.run}
TITLES = {"settings": "1. Accuracy by setting (Table 1)", "per_affordance": "2. Per-affordance accuracy (80/20 split)",
          "acquisition": "3. Acquiring a new affordance (leave-one-out)", "noise": "4. Label noise",
          "incremental": "5. Incremental learning", "uncertainty": "6. Calibration and uncertainty-guided fallback",
          "conformal": "7. Conformal calibration (beyond the paper)", "fidelity": "8. Export fidelity"}


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {}
    for mod in ("numpy", "torch", "onnxruntime", "open_clip", "sklearn"):
        try:
            versions[mod] = __import__(mod).__version__
        except (ImportError, AttributeError):
            versions[mod] = None
    return {"cpu": cpu, "cpus": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0],
            "versions": versions}


def planned_units(ctx: Context) -> dict[str, float]:
    """Work units per section, for that section's progress bar: a pass of one model over the dataset (its
    training, if any, with its embeddings or predictions) is one, a few-shot fit or an incremental round 0.02
    of one; sections that do not step have a nominal total."""
    cfg = ctx.cfg
    seen, _ = seen_lists(ctx.ds)
    fits = len([s for s in cfg.shots if s]) * cfg.seeds * 0.02
    loo = len(acquisition.held_out_affordances(ctx))
    # section 1: the zero-shot row(s), each variant, and the shipped model with its latency
    settings = 1.0 + bool(cfg.init_weights) + len(VARIANTS) + (ctx.model_dir is not None)
    units = {"settings": float(settings), "per_affordance": 1.0, "acquisition": loo * (1.0 + fits),
             "noise": float(len([n for n in cfg.noise_levels if n])) + (1.0 if 0 in cfg.noise_levels else 0.0),
             "incremental": 1.0 + 3 * (1 + 2 * cfg.seeds) * 0.02, "uncertainty": 0.3, "conformal": 0.2,
             "fidelity": 0.3}
    return {k: v for k, v in units.items() if k in cfg.sections}


def dataset_meta(ctx: Context) -> dict:
    m = ctx.ds.meta
    seen, unseen = seen_lists(ctx.ds)
    return {"path": str(ctx.cfg.dataset), "name": m.get("name"), "synthetic": bool(m.get("synthetic")),
            "note": m.get("note"), "seed": m.get("seed"), "objects": m.get("objects"),
            "records": len(ctx.ds.records), "images": len({r.image for r in ctx.ds.records}),
            "splits": dict(sorted(Counter(r.split for r in ctx.ds.records).items())),
            "affordances": ctx.ds.affordances, "seen_affordances": seen, "unseen_affordances": unseen,
            "seen_classes": m.get("seen_classes"), "unseen_classes": m.get("unseen_classes"),
            "split_letters_mapped_from": m.get("split_letters_mapped_from")}


def run_report(cfg: ReportConfig, argv: list[str] | None = None) -> dict:
    """Run (or resume) every section asked; write ``results.json``, ``report.md`` and the PNGs."""
    if cfg.quick:
        cfg = cfg.quick_version()
    t0 = time.monotonic()
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    ctx = Context(cfg)
    plan = planned_units(ctx)
    ctx.progress = Progress(sum(plan.values()), cfg.progress, stages=len(plan))
    sections: dict[str, Any] = {}
    try:
        for name in SECTIONS:
            if name not in cfg.sections:
                continue
            ts = time.monotonic()
            log.info("section %s", TITLES[name])
            ctx.progress.stage(TITLES[name], plan[name])
            res = RUNNERS[name](ctx)
            res["_meta"]["wall_s"] = round(time.monotonic() - ts, 2)
            sections[name] = res
            ctx.progress.end_stage()
            log.info("section %s: %s in %.1f s", name, "cached" if res["_meta"].get("cached") else "computed",
                     res["_meta"]["wall_s"])
    finally:
        ctx.progress.close()
    results = {"format": FORMAT, "meta": {
        "command": "a4d-edge " + " ".join(argv) if argv else None, "started_at": started,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "wall_s": round(time.monotonic() - t0, 1),
        "quick": cfg.quick, "seed": cfg.seed, "seeds": cfg.seeds, "threads": cfg.threads, "backend": cfg.backend,
        "machine": machine(),
        "dataset": dataset_meta(ctx), "run": ctx.describe(), "citation": paper.CITE}, "sections": sections}
    out = Path(cfg.out)
    atomic_write_text(out / "results.json", json.dumps(results, indent=1, default=_json_default))
    saved: dict = json.loads((out / "results.json").read_text())
    render(saved, out)
    return saved


def render(results: dict, out: Path) -> str:
    """Draw the figures and write ``report.md`` from ``results`` (what results.json holds)."""
    from .plots import draw_all

    files = draw_all(results, Path(out), results["meta"].get("citation", paper.CITE))
    text = markdown(results, files)
    atomic_write_text(Path(out) / "report.md", text)
    return text


# ---------------------------------------------------------------- markdown

def f3(x: Any) -> str:
    return "—" if x is None or (isinstance(x, float) and x != x) else f"{x:.3f}"


def pct(x: Any) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def figure_files(results: dict) -> dict[str, list[str]]:
    """The PNG names :func:`render` writes for these results (without drawing)."""
    from .plots import PLOTS

    sec = results["sections"]
    files = {n: [PLOTS[n][0]] for n in PLOTS if n in sec and not sec[n].get("skipped")}
    if "uncertainty" in sec and sec["uncertainty"].get("splits"):
        files["uncertainty"] = ["reliability.png", "risk_coverage.png", "fallback.png"]
    if "conformal" in sec and sec["conformal"].get("levels"):
        files["conformal"] = ["conformal.png"]
    return files


def markdown(results: dict, files: dict[str, list[str]] | None = None) -> str:
    """The report's text: a pure function of ``results`` (the test recomputes it from results.json)."""
    files = figure_files(results) if files is None else files
    m = results["meta"]
    d = m["dataset"]
    cite = m.get("citation", paper.CITE)
    mach = m["machine"]
    lines = ["# A4D evaluation report", ""]
    if d.get("synthetic"):
        lines += [f"**Synthetic data.** `{d['path']}` is the project's affordance world "
                  f"({d.get('note') or 'synthetic'}); "
                  "every number below is measured on rendered objects with physics labels, not on photos.", ""]
    lines += [
        "| | |", "|---|---|",
        f"| dataset | `{d['path']}` ({d.get('name') or 'user dataset'}), {d['records']} labelled crops, {d['images']} "
        f"images; world seed {d.get('seed')} |",
        f"| splits | {', '.join(f'{k} {v}' for k, v in d['splits'].items())} |",
        f"| affordances | seen: {', '.join(d['seen_affordances'])}; unseen: "
        f"{', '.join(d['unseen_affordances']) or '—'} |",
        f"| run | {'**quick** (every experiment shrunk)' if m.get('quick') else 'full'}; seed {m['seed']}, "
        f"{m['seeds']} "
        f"draws per few-shot point; arch `{m['run']['arch']}`, single-model variant `{m['run']['variant']}`, "
        f"{m['run']['epochs']} epochs, lr {m['run']['lr']}, batch {m['run']['batch_size']}; starting weights: "
        f"{m['run']['init_weights'] or 'random initialisation'} |",
        f"| shipped model | {m['run']['model'] or '— (no --model: sections 1 latency and 8 need one)'} |",
        f"| machine | {mach['cpu']}, {mach['cpus']} CPUs, {mach['platform']}; {m['threads']} threads; "
        f"torch {mach['versions'].get('torch')}, onnxruntime {mach['versions'].get('onnxruntime')} |",
        f"| wall time | {m['wall_s'] / 60:.1f} min this run ({m['started_at']} → {m['finished_at']}); cached "
        f"sections count their first computation: "
        + ", "
          "".join(f"{k} {v['_meta'].get('compute_s', 0) / 60:.1f} min" for k, v in results["sections"].items()) + " |",
    ]
    if m.get("command"):
        lines.append(f"| command | `{m['command']}` |")
    if d.get("split_letters_mapped_from"):
        lines.append(f"| note | the dataset was written with the {d['split_letters_mapped_from']}; read with "
                     f"the paper's letters |")
    lines += ["", f"Every number is in `results.json` beside this file; the paper's figures are from {cite}.", ""]
    for name in SECTIONS:
        sec = results["sections"].get(name)
        if sec is None:
            continue
        lines += [f"## {TITLES[name]}", ""]
        lines += RENDER[name](sec, cite)
        for png in files.get(name, []):
            lines += ["", f"![{name}]({png})"]
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _settings(s: dict, cite: str) -> list[str]:
    letters = ("A", "B", "C", "D")
    split = {c: f"test_{c}" for c in letters}
    out = ["Decision λ > ½ against the label, per setting (A = seen classes × seen affordances, B = seen classes × "
           "unseen affordances, C = unseen classes × seen affordances, D = unseen × unseen). Each cell: accuracy "
           "± its standard error clustered by object / balanced accuracy (0.5 for any constant answer).", "",
           "| model | "
           "" + " | ".join(f"{c} ({s['settings'][split[c]].split(': ')[1]})" for c in letters) + " | paper row |",
           "|---|" + "---|" * 5]
    zs_row = "zero-shot (init)" if any(r["name"] == "zero-shot (init)" for r in s["rows"]) else "zero-shot (untrained)"
    for r in s["rows"]:
        cells = []
        for c in letters:
            v = r["splits"].get(split[c], {})
            cells.append("—" if not v.get("n") else
                         f"{f3(v['accuracy'])} ± {f3(v.get('se'))} / {f3(v.get('balanced_accuracy'))}")
        prow = s["paper_row"].get("zero-shot (init)" if r["name"] == zs_row else r["name"])
        pr = " / ".join(f3(s["paper"][prow][c]) for c in letters) if prow else "—"
        out.append(f"| {r['name']} | " + " | ".join(cells) + f" | {prow + ': ' + pr if prow else '—'} |")
    out.append("| best constant guess | " + " | ".join(f3(s["constant"].get(split[c], {}).get("accuracy"))
                                                    for c in letters) + " | — |")
    out += ["", "| model | what | " + " | ".join(f"n {c}" for c in letters) + " | ECE A (η) | uncertain A (τ = "
            f"{s['tau']}) |", "|---|---|" + "---|" * 6]
    for r in s["rows"]:
        a = r["splits"].get("test_A", {})
        out.append(f"| {r['name']} | {r['what']} | " + " | ".join(str(r["splits"].get(split[c], {}).get("n", 0))
                                                              for c in letters)
                   + f" | {f3(a.get('ece'))} | {f3(a.get('uncertain_rate'))} |")
    lat = s.get("latency")
    if lat:
        out += ["", f"Latency through the fused graph ({lat['precision']}, {lat['input_size']} px, batch 1, "
                f"{lat['threads']} threads, median of {lat['repeats']}): **{lat['image_ms']:.2f} ms per image** with "
                f"all {lat['k']} axes (p90 {lat['image_p90_ms']:.2f} ms), i.e. {lat['per_affordance_ms']:.2f} ms per "
                f"affordance; a one-axis head {lat['one_axis_ms']:.2f} ms; decode-free resize of a "
                f"{lat['image_size'][0]}×{lat['image_size'][1]} crop {lat['prepare_ms']:.2f} ms. "
                f"{cite}: 22 ms per affordance."]
    out += ["", f"Paper ({cite}, Table 1): A4D unfrozen 0.942 / 0.608 / 0.863 / 0.605, frozen-vision 0.962 on A, "
            "frozen-text 0.875 / 0.508 / 0.869 / 0.665, CLIP zero-shot 0.481 / 0.308 / 0.594 / 0.400."]
    out += ["", "Reading: " + _settings_reading(s)]
    return out


def _settings_reading(s: dict) -> str:
    var = [r for r in s["rows"] if r["kind"] in ("variant", "graph")]
    parts = []
    for c in ("A", "B", "C", "D"):
        best = max(var, key=lambda r: r["splits"].get(f"test_{c}", {}).get("accuracy") or -1, default=None)
        if best is None or not best["splits"].get(f"test_{c}", {}).get("n"):
            continue
        acc = best["splits"][f"test_{c}"]["accuracy"]
        const = s["constant"].get(f"test_{c}", {}).get("accuracy")
        parts.append(f"{c}: best {best['name']} {f3(acc)} against {f3(const)} for the constant guess")
    return ("; ".join(parts) + ". Seen affordances (A, C) are where the A4D loss acts; unseen affordances (B, D) "
            "rely on zero-shot text axes, which a text tower that never saw those words cannot give — read them "
            "against the constant guess, as labels there are imbalanced. Differences from the paper come from the "
            "synthetic world, the small model and, where the text tower was trained from scratch, the absence of a "
            "language prior.")


def _per_affordance(s: dict, cite: str) -> list[str]:
    out = [f"{s['n_test']} crops of {s['test_images']} held-out images (of {s['images']}), images split 80/20 "
           f"at random "
           f"as in the paper (views of one object may fall on both sides). Variant `{s['variant']}`.", "",
           f"| affordance | n | accuracy | zero-shot ({s['zero_shot_of']}) | best constant | paper: A4D | "
           "paper: base CLIP |", "|---|---|---|---|---|---|---|"]
    for a, v in s["per_affordance"].items():
        out.append(f"| {a} | {v['n']} | {f3(v['accuracy'])} | {f3(v['zero_shot'])} | {f3(v['constant'])} | "
                   f"{f3(s['paper']['A4D'].get(a))} | {f3(s['paper']['Base CLIP'].get(a))} |")
    o = s["overall"]
    out.append(f"| **overall** | {o['n']} | **{f3(o['accuracy'])}** (balanced {f3(o['balanced_accuracy'])}) | "
               f"{f3(o['zero_shot'])} | {f3(o['constant'])} | {f3(s['paper']['A4D']['overall'])} | "
               f"{f3(s['paper']['Base CLIP']['overall'])} |")
    out += ["", f"Paper columns: {cite}, appendix table (80/20 image-level split of its own photos; it reports every "
            "base affordance at 0.949 or above)."]
    return out


def _acquisition(s: dict, cite: str) -> list[str]:
    out = [f"Held out in turn: {', '.join(s['held_out'])} (variant `{s['variant']}` trained without each). Labels are "
           f"drawn per object, stratified, from objects outside training; {s['seeds']} draws per point; accuracy on "
           f"the crops of the objects not drawn. `text`: {s['text_steps']} steps on the text tower with replay; "
           "`prototype`: endpoints from the embeddings. Earlier affordances: mean accuracy on their test crops "
           "(A and C) after the update, and its change.", ""]
    shots = sorted({int(k) for c in s["curve"].values() for k in c})
    out += ["| learner | " + " | ".join(f"{n} labels" for n in shots) + " |", "|---|" + "---|" * len(shots)]
    for learner, pts in s["curve"].items():
        out.append(f"| {learner}: new affordance | " + " | ".join(
            f"{f3(pts[str(n)]['accuracy'])} ± {f3(pts[str(n)]['accuracy_sd_affordances'])}" if str(n) in pts else "—"
            for n in shots) + " |")
        out.append(f"| {learner}: earlier affordances (change) | " + " | ".join(
            f"{f3(pts[str(n)]['earlier'])} ({'+' if (pts[str(n)]['earlier_change'] or 0) >= 0 else ''}"
            f"{f3(pts[str(n)]['earlier_change'])})" if str(n) in pts else "—" for n in shots) + " |")
    any_c: dict = next(iter(s["curve"].values()), {})
    out.append("| best constant guess | " + " | ".join(f3(any_c[str(n)]["constant"]) if str(n) in any_c else "—"
                                                    for n in shots) + " |")
    out += ["", f"{cite}: {s['paper']['text']}."]
    if s["notes"]:
        out += ["", "Notes: " + "; ".join(s["notes"][:8]) + ("; …" if len(s["notes"]) > 8 else "")]
    return out


def _noise(s: dict, cite: str) -> list[str]:
    out = [f"Training labels flipped at random ({s['train_records']} training records), variant `{s['variant']}`, "
           "accuracy on the clean test labels of the seen affordances.", "",
           "| labels flipped | flipped records | A: accuracy ± SE | C: accuracy ± SE | A + C balanced |",
           "|---|---|---|---|---|"]
    for r in s["rows"]:
        out.append(f"| {r['noise_percent']} % | {r['flipped']} | {f3(r['test_A'].get('accuracy'))} ± "
                   f"{f3(r['test_A'].get('se'))} | {f3(r['test_C'].get('accuracy'))} ± {f3(r['test_C'].get('se'))} | "
                   f"{f3(r['seen_affordances'].get('balanced_accuracy'))} |")
    out += ["", f"{cite}: {s['paper']['text']}."]
    return out


def _incremental(s: dict, cite: str) -> list[str]:
    out = [f"Seed affordances: {', '.join(s['seed_affordances'])}; added one per round: {', '.join(s['added'])}. Each "
           f"round fine-tunes the text tower ({s['text_steps']} steps, frozen vision) on the new affordance only, no "
           "replay. Cells: seed-affordance accuracy / new-affordance accuracy (test crops, A and C).", ""]
    strategies = list(s["strategies"])
    out += ["| round | added | " + " | ".join(f"{st} (n)" for st in strategies) + " | "
            + " | ".join(f"paper {st}" for st in strategies) + " |",
            "|---|---|" + "---|" * (2 * len(strategies))]
    rounds = len(next(iter(s["strategies"].values())))
    for i in range(rounds):
        cells = []
        for st in strategies:
            r = s["strategies"][st][i]
            cells.append(f"{f3(r['seed_accuracy'])} / {f3(r['new_accuracy'])} ({r['n_train']})")
        pcells = []
        for st in strategies:
            ps = s["paper"].get(st)
            pcells.append(f"{f3(ps['seed'][i])} / {f3(ps['new'][i])}" if ps and i < len(ps["seed"]) else "—")
        added = s["strategies"][strategies[0]][i]["added"] or "(seed)"
        out.append(f"| {i} | {added} | " + " | ".join(cells) + " | " + " | ".join(pcells) + " |")
    out += ["", f"{cite}: all-samples updates drop the seed accuracy from 0.985 to 0.579 over three rounds "
            "(seed: liftable, containable, stackable, openable, rollable); 5- and 10-shot updates forget far less."]
    return out


def _uncertainty(s: dict, cite: str) -> list[str]:
    out = [f"Model under test: {s['source']}. Affordances with calibration data: {', '.join(s['affordances'])}. "
           f"τ = {s['tau']}. The oracle answers with the dataset's label.", ""]
    out += ["| setting | n | accuracy | ECE before (r) | ECE after (η) | uncertain (τ) | AURC by η | AURC by λ | "
            "accuracy, 20 % sent (η / λ) | sent for 93 % (η / λ) | sent for 97.1 % (η / λ) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, v in s["splits"].items():
        sm = v["summary"]
        rc = v["risk_coverage"]
        out.append(f"| {k} | {v['n']} | {f3(sm.get('accuracy'))} | {f3(sm.get('ece_raw'))} | {f3(sm.get('ece'))} | "
                   f"{f3(sm.get('uncertain_rate'))} | {f3(rc['eta']['aurc'])} | {f3(rc['lambda']['aurc'])} | "
                   f"{f3(v['at_20']['eta'])} / {f3(v['at_20']['lambda'])} | {pct(v['deferred_for_93']['eta'])} / "
                   f"{pct(v['deferred_for_93']['lambda'])} | {pct(v['deferred_for_971']['eta'])} / "
                   f"{pct(v['deferred_for_971']['lambda'])} |")
    out += ["", "τ sweep (fraction sent to the oracle / accuracy with its answers):", "",
            "| τ | " + " | ".join(s["splits"]) + " |", "|---|" + "---|" * len(s["splits"])]
    taus = [t["tau"] for t in next(iter(s["splits"].values()))["tau_sweep"]] if s["splits"] else []
    for i, t in enumerate(taus):
        out.append(f"| {t} | " + " | ".join(f"{f3(v['tau_sweep'][i]['deferred'])} / {f3(v['tau_sweep'][i]['accuracy'])}"
                                           for v in s["splits"].values()) + " |")
    oc = s.get("oracle_check", {})
    if oc.get("checked"):
        out += ["", f"Simulator oracle re-check: {oc['agree']}/{oc['checked']} of the least certain "
                "(object, affordance) "
                "pairs got the dataset's label from a fresh physics run."]
    elif oc:
        out += ["", f"Oracle: {oc.get('note')}."]
    out += ["", f"{cite}: {s['paper']['C']['text']}; {s['paper']['A']['text']}."]
    return out


def _conformal(s: dict, cite: str) -> list[str]:
    t = s.get("ties", {})
    if s.get("score") == "lambda":
        scores = (f"scores λ, unclipped ({pct(t.get('tied'))} tied with another score of their affordance; "
                  f"r = clip(λ, 0, 1) would have tied {pct(t.get('r_at_0'))} at 0 and {pct(t.get('r_at_1'))} at 1)")
    else:  # a report from before contract a4d.fused/v2
        scores = f"scores r (ties: {pct(t.get('at_0'))} at r = 0, {pct(t.get('at_1'))} at r = 1)"
    out = [f"Label-conditional split conformal per affordance on the {s['calib_n']} `calib` {scores}. Uncertain ⇔ the "
           "set holds both labels. Interval: where split conformal puts the empirical coverage for these sample "
           "sizes (95 %, beta-binomial per affordance and class, every crop an independent draw); by object: the "
           "95 % range over random re-splits of `calib` and A by object (an object's views move together); "
           "A is exchangeable with `calib`, C (unseen classes) "
           f"is not. Model: {s['source']}.", "",
           "| α | setting | n | coverage (1 − α) | 95 % interval allowed | within | by object: interval, within | "
           "per class (0 / 1) | deferred | empty sets | "
           "accuracy kept | isotonic, same fraction: accuracy kept |", "|---" * 12 + "|"]
    for a in s["alphas"]:
        for k, v in s["levels"][str(a)]["splits"].items():
            pi = v["predicted_interval"]
            pc = v["per_class"]
            ri = v.get("resplit_interval")
            by_object = f"{f3(ri[0])}–{f3(ri[1])}, {'yes' if v['within_resplit'] else 'no'}" if ri else "—"
            out.append(f"| {a} | {k} | {v['n']} | {f3(v['coverage'])} ({f3(v['target'])}) | {f3(pi[0])}–{f3(pi[1])} | "
                       f"{'yes' if v['within'] else 'no'} | {by_object} | "
                       f"{f3(pc['0']['coverage'])} / {f3(pc['1']['coverage'])} | "
                       f"{f3(v['deferred'])} | {f3(v['empty'])} | {f3(v['accuracy_kept'])} | "
                       f"{f3(v['isotonic_matched']['accuracy_kept'])} |")
    fc = s.get("fold_check") or {}
    if fc:
        out += ["", "Runtime form (`a4d-edge calibrate --calibration conformal "
                f"--alpha {fc['alpha']} --tau {fc['tau']}`): "
                f"the sets folded into the isotonic tables give the graph's rule τ < η < 1 − τ; on the "
                f"{fc['rows']} test "
                f"rows it disagrees with the conformal reference on **{fc['mismatches']}**."]
    rr = s.get("rerun")
    if rr:
        out += ["", f"This section was recomputed on its own ({rr['at']}, `{rr['command']}`; {rr['why']}); the other "
                "sections are from the run in the header."]
    out += ["", f"{cite} leaves conformal calibration to future work; this section has no paper figure."]
    return out


def _fidelity(s: dict, cite: str) -> list[str]:
    if s.get("skipped"):
        return [f"Skipped: {s['skipped']}."]
    out = [f"torch (`{s['checkpoint']}`) + the numpy reference against the graph, same crops and head, τ = {s['tau']}. "
           f"Encoder fingerprints "
           f"{'match' if s['same_encoder'] else '**differ** (the checkpoint is not the exported encoder)'}.",
           "", "| graph | decisions | decision flips | uncertain flips | max \\|Δη\\| | max \\|Δλ\\| | closest call "
           "\\|λ − ½\\| | "
           + " | ".join(f"{c}: torch → graph" for c in ("A", "B", "C", "D")) + " |", "|---|" + "---|" * 10]
    for prec, g in s["graphs"].items():
        per = g["per_setting"]
        out.append(f"| {prec} (`{g['file']}`) | {g['decisions']} | {g['decision_flips']} | {g['uncertain_flips']} | "
                   f"{g['max_abs_prob']:.2e} | {g['max_abs_lambda']:.2e} | {g['closest_call']:.2e} | "
                   + " | ".join(f"{f3(per[c]['torch'])} → {f3(per[c]['graph'])}" if c in per else "—"
                                for c in ("A", "B", "C", "D")) + " |")
    if "int8" not in s["graphs"]:
        out += ["", "int8: not shipped with this model (`a4d-edge export` keeps it only when it wins here within the "
                "flip gate; its report says why)."]
    return out


RENDER = {"settings": _settings, "per_affordance": _per_affordance, "acquisition": _acquisition, "noise": _noise,
          "incremental": _incremental, "uncertainty": _uncertainty, "conformal": _conformal, "fidelity": _fidelity}


__all__ = ["ReportConfig", "markdown", "render", "run_report"]
