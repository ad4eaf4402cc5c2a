"""What the console does, as plain synchronous calls on the running peer and its store.

The web layer (``app.py``) runs each call in a small bounded thread pool, never on its
event loop, and each call is one or a few short store transactions (the store's own, see
``store/``): the peer's intake waits at most one such transaction for the store's lock,
however many browsers are open. Bad input raises a :class:`UserInputError` subclass whose
*type* says which HTTP status it gets (``app.py`` maps types, never message text) and
changes nothing. See ``docs/console.md``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from a4d_edge import bundle as bundle_mod
from a4d_edge.errors import UserInputError
from a4d_edge.method import predict
from a4d_edge.schema import SEQ_MAX
from a4d_edge.vocabulary import BASE_AFFORDANCES, antonym_of, check_name

from ..human import LABEL_STATUSES, check_who
from ..oracles.base import Label, Usage
from ..store import StoredCrop, VocabEntry
from ..vocab import NameRecord

log = logging.getLogger("a4d_edge.discovery.console")

ACTIONS = ("accept", "reject", "merge", "rename")
MAX_EXCLUDE = 500
MAX_QUEUE = 32
CANDIDATES = 64  # crops fetched per name for the queue (more when a tab excludes many)
CANDIDATES_TTL_S = 2.0  # shared by every tab: on a 20000-crop store one fetch costs ~40 ms of store time


class NotFound(UserInputError):
    """The thing named (label, bundle, vocabulary entry) does not exist: HTTP 404."""


class NotInVocabulary(UserInputError):
    """A label for a name the vocabulary does not have (or rejected): HTTP 422."""


class Conflict(UserInputError):
    """The request is well formed but the state forbids it (a base name, a running axis): HTTP 409."""


class PushFailed(UserInputError):
    """The peer's publisher did not take the bundle (its counters say push_failed): HTTP 503."""


def _definitions() -> tuple[dict[str, str], str]:
    """The operational meanings the VLM oracle is given (``a4d_edge/prompts/label.toml``): one wording for all."""
    try:
        from ..prompts import load_template

        t = load_template("label")
        return dict(t.tables.get("definitions", {})), ""
    except Exception:  # noqa: BLE001 - definitions are informative; the page works without them
        log.debug("no label template definitions", exc_info=True)
        return {}, ""


class ConsoleBackend:
    """The console's operations on ``peer`` (a :class:`~a4d_edge.discovery.peer.DiscoveryPeer`)."""

    def __init__(self, peer: Any):
        self.peer = peer
        self.store = peer.store
        self.min_labels = int(peer.cfg.learn.min_labels)
        self.definitions, _ = _definitions()
        self._cand: dict[str, tuple[float, int, list[StoredCrop]]] = {}  # name → (when, limit, crops)
        self._cand_lock = threading.Lock()

    # ------------------------------------------------------------ names

    def _vocab(self) -> dict[str, VocabEntry]:
        return {e.name: e for e in self.store.vocab()}

    def labelable(self, vocab: dict[str, VocabEntry] | None = None) -> list[str]:
        """Names a person may label: vocabulary entries not rejected, and every axis of the running bundle."""
        vocab = self._vocab() if vocab is None else vocab
        names = [n for n, e in vocab.items() if e.status in LABEL_STATUSES]
        return list(dict.fromkeys([*self.peer.current.names, *names]))

    def check_labelable(self, name: Any) -> str:
        if not isinstance(name, str):
            raise UserInputError(f"affordance must be a name, got {name!r}")
        try:
            check_name(name)
        except ValueError as e:
            raise NotInVocabulary(str(e)) from None
        entry = self.store.vocab_entry(name)
        if name in self.peer.current.names:
            return name
        if entry is None:
            raise NotInVocabulary(f"affordance {name!r} is not in the vocabulary")
        if entry.status not in LABEL_STATUSES:
            merged = entry.provenance.get("merged_into")
            raise NotInVocabulary(f"affordance {name!r} was {entry.status}"
                                  + (f" (merged into {merged!r})" if merged else ""))
        return name

    def antonym(self, name: str, vocab: dict[str, VocabEntry] | None = None) -> str:
        entry = (vocab or {}).get(name) if vocab is not None else self.store.vocab_entry(name)
        if entry is not None and entry.antonym:
            return entry.antonym
        try:
            return self.peer.vocab.antonym(name)[0]
        except Exception:  # noqa: BLE001 - the memory may not know a store-only name
            return antonym_of(name)

    def targets(self) -> list[dict]:
        """Each labelable name with its labels against what the learner needs, neediest first."""
        vocab = self._vocab()
        counts = self.store.label_counts()
        in_bundle = set(self.peer.current.names)
        learning = set(self.peer.learning_targets())
        out: list[dict[str, Any]] = []
        for name in self.labelable(vocab):
            c = counts.get(name, {})
            have = int(sum(c.values()))
            need = 0 if name in in_bundle else max(0, self.min_labels - have)
            out.append({"name": name, "have": have, "positive": int(c.get(1, 0)), "negative": int(c.get(0, 0)),
                        "need": need, "needed": self.min_labels, "in_bundle": name in in_bundle,
                        "learning": name in learning, "support": _support(vocab.get(name))})
        # neediest first; among equals, the name more crops were proposed for (what the robots' tasks ask for)
        out.sort(key=lambda t: (t["need"] <= 0, not t["learning"], -t["need"], -t["support"]))
        return out

    # ------------------------------------------------------------ the label queue

    def _etas(self, crops: Sequence[StoredCrop], name: str) -> list[tuple[float | None, bool | None, str]]:
        """(η, uncertain, source) per crop: the running bundle's when it has the axis, else the robot's at capture."""
        cur = self.peer.current
        out: list[tuple[float | None, bool | None, str]] = [(None, None, "")] * len(crops)
        if name in cur.names:
            idx = [i for i, c in enumerate(crops)
                   if c.dim == cur.axes.dim and (c.encoder is None or c.encoder == self.peer.encoder)]
            if idx:
                z = np.stack([crops[i].embedding for i in idx])
                pred = predict(z, cur.axes, cur.tables, float(self.peer.tau))
                k = cur.names.index(name)
                for j, i in enumerate(idx):
                    out[i] = (float(pred.prob[j, k]), bool(pred.uncertain[j, k]), f"running bundle v{cur.version}")
        for i, c in enumerate(crops):
            if out[i][0] is None and name in c.names:
                k = c.names.index(name)
                out[i] = (float(c.probs[k]), bool(c.uncertain[k]),
                          f"robot {c.robot} at capture (bundle v{c.bundle_version})")
        return out

    def queue(self, n: int = 8, exclude: Iterable[str] = ()) -> dict:
        """The next ``n`` (crop, affordance) questions, most useful to the learner first.

        Stratified: names that still need labels take turns (neediest first), each giving
        its most uncertain crop (smallest |η − ½|; a crop with no η at all first, since no
        model can answer it); names that need nothing more follow the same way.
        ``exclude``: ``"<crop_id>:<name>"`` keys the page holds, skipped or just answered.
        """
        n = max(1, min(int(n), MAX_QUEUE))
        skip = set(list(exclude)[:MAX_EXCLUDE])
        targets = self.targets()
        vocab = self._vocab()
        ranked: dict[str, list[dict]] = {}
        for t in targets:
            name = t["name"]
            crops = self._candidates(name, min(max(CANDIDATES, n + len(skip) + 8), 4 * CANDIDATES))
            crops = [c for c in crops if f"{c.id}:{name}" not in skip]
            etas = self._etas(crops, name)
            items = [self._item(c, name, eta, t, vocab) for c, eta in zip(crops, etas, strict=True)]
            items.sort(key=lambda it: (it["eta"] is not None, 1.0 if it["margin"] is None else it["margin"]))
            ranked[name] = items
        order: list[dict] = []
        for group in ([t for t in targets if t["need"] > 0], [t for t in targets if t["need"] <= 0]):
            lists = [ranked[t["name"]] for t in group]
            i = 0
            while len(order) < n and any(i < len(x) for x in lists):
                order += [x[i] for x in lists if i < len(x)]
                i += 1
        items = order[:n]
        for it in items:  # what the oracles said about the crop so far (one small query each)
            it["answers"] = self._answers(it["crop_id"])
        return {"items": items, "targets": targets}

    def _candidates(self, name: str, limit: int) -> list[StoredCrop]:
        """``crops_to_label(name)``, shared for a moment by every tab (answered crops are dropped at once)."""
        now = time.monotonic()
        with self._cand_lock:
            got = self._cand.get(name)
        if got is not None and now - got[0] < CANDIDATES_TTL_S and got[1] >= limit:
            return list(got[2])
        crops = self.store.crops_to_label(name, limit=limit)
        with self._cand_lock:
            self._cand[name] = (now, limit, crops)
        return list(crops)

    def _forget(self, name: str, crop_id: int | None = None) -> None:
        with self._cand_lock:
            got = self._cand.get(name)
            if got is None:
                return
            if crop_id is None:
                self._cand.pop(name, None)
            else:
                self._cand[name] = (got[0], got[1], [c for c in got[2] if c.id != crop_id])

    def _item(self, c: StoredCrop, name: str, eta: tuple[float | None, bool | None, str], target: dict,
              vocab: dict[str, VocabEntry]) -> dict:
        value, unc, source = eta
        return {
            "key": f"{c.id}:{name}", "crop_id": c.id, "affordance": name,
            "question": f"Is this object {name.replace('_', ' ')} for the robot?",
            "definition": self.definitions.get(name, ""), "antonym": self.antonym(name, vocab),
            "eta": None if value is None else round(value, 4), "uncertain": unc, "eta_source": source,
            "margin": None if value is None else round(abs(value - 0.5), 4),
            "robot": c.robot, "camera": c.camera, "seq": c.seq, "object_id": c.object_id,
            "detector_label": c.detector_label, "task": c.task, "received_ns": c.received_ns,
            "image": f"/crop/{c.id}.jpg", "have": target["have"], "need": target["need"],
            "needed": target["needed"],
        }

    def _answers(self, crop_id: int) -> list[dict]:
        out = []
        for lab in self.store.labels(crop_id=crop_id):
            out.append({"kind": "label", "oracle": lab.oracle, "affordance": lab.affordance, "value": lab.value,
                        "confidence": lab.confidence, "evidence": lab.evidence[:500], "created_ns": lab.created_ns})
        for p in self.store.proposals(crop_id=crop_id):
            out.append({"kind": "proposal", "oracle": p.oracle, "affordances": p.affordances,
                        "evidence": (p.raw or "")[:500], "created_ns": p.created_ns})
        return out[-12:]

    def crop_jpeg(self, crop_id: int) -> bytes:
        return self.store.crop(int(crop_id)).jpeg  # UnknownCrop (404) when absent

    def add_label(self, who: str, crop_id: Any, affordance: Any, value: Any, think_ms: Any = None) -> dict:
        """A person's answer, stored as the oracle ``human:<who>`` (one transaction, committed on return)."""
        who = check_who(who)
        crop_id = _int(crop_id, "crop_id")
        name = self.check_labelable(affordance)
        v = _value(value)
        think_s = 0.0
        if think_ms is not None:
            try:
                think_s = float(think_ms) / 1e3
            except (TypeError, ValueError, OverflowError):  # OverflowError: 10**400
                raise UserInputError(f"think_ms must be a number, got {_short(think_ms)}") from None
            if not math.isfinite(think_s):
                raise UserInputError(f"think_ms must be a finite number, got {_short(think_ms)}")
            think_s = max(0.0, min(think_s, 86400.0))
        label = Label(affordance=name, value=v, confidence="high", oracle=f"human:{who}",
                      evidence=f"{who} answered {'yes' if v else 'no'} in the console", raw_value=v,
                      details={"answer": "y" if v else "n", "source": "console"}, raw="y" if v else "n",
                      usage=Usage(latency_s=think_s))
        label_id = self.store.add_label(crop_id, label, who=who)  # UnknownCrop (404): nothing written
        self._forget(name, crop_id)
        log.debug("%s labelled crop %d %s=%d", who, crop_id, name, v)
        return {"label_id": label_id, "crop_id": crop_id, "affordance": name, "value": v, "oracle": label.oracle}

    def undo(self, who: str, label_id: Any) -> dict:
        """Withdraw ``who``'s own label ``label_id`` (the page's ``u``)."""
        who = check_who(who)
        lab = self.store.delete_label(_int(label_id, "label_id"), oracle=f"human:{who}")
        if lab is None:
            raise NotFound(f"no label {label_id} by human:{who} to undo")
        self._forget(lab.affordance)  # the crop is unlabelled again: fetch afresh
        return {"undone": lab.id, "crop_id": lab.crop_id, "affordance": lab.affordance, "value": lab.value}

    # ------------------------------------------------------------ vocabulary

    def vocabulary(self) -> dict:
        vocab = self._vocab()
        counts = self.store.label_counts()
        cur = self.peer.current
        learning = set(self.peer.learning_targets())
        rows: list[dict[str, Any]] = []
        for e in vocab.values():
            prov, mem = e.provenance, e.provenance.get("memory") or {}
            first = mem.get("first_seen") or {}
            c = counts.get(e.name, {})
            have = int(sum(c.values()))
            rows.append({
                "name": e.name, "antonym": e.antonym or self.antonym(e.name, vocab), "status": e.status,
                "proposed_by": list(prov.get("proposed_by") or mem.get("proposed_by") or []),
                "n_crops": _support(e),
                "first_seen_ns": prov.get("first_seen_ns") or e.created_ns, "first_seen_at": first.get("at"),
                "source": prov.get("source") or first.get("source"),
                "merged_into": prov.get("merged_into") or mem.get("merged_into"),
                "curated": prov.get("curated"), "labels": have, "positive": int(c.get(1, 0)),
                "negative": int(c.get(0, 0)), "needed": self.min_labels, "in_bundle": e.name in cur.names,
                "learning": e.name in learning, "base": e.name in BASE_AFFORDANCES,
                "definition": self.definitions.get(e.name, ""),
            })
        rank = {"proposed": 0, "accepted": 1, "base": 2, "rejected": 3}
        rows.sort(key=lambda r: (rank.get(r["status"], 9), r["name"]))
        return {"entries": rows, "needed": self.min_labels, "bundle": {"version": cur.version, "names": cur.names}}

    def curate(self, who: str, action: str, name: Any, target: Any = None) -> dict:
        """accept / reject / merge (into ``target``) / rename (to ``target``) one vocabulary entry.

        The store is written first (the record of the decision, with who and when), then
        the peer's vocabulary memory, so the labeler and learner follow it at once and the
        peer's next proposal writes the same status back instead of undoing it. Merge and
        rename copy the name's latest labels to the target (crops the target has no label
        for), so a person's answers are not lost to a spelling.
        """
        who = check_who(who)
        if action not in ACTIONS:
            raise UserInputError(f"vocabulary action must be one of {ACTIONS}, got {action!r}")
        if not isinstance(name, str) or not name:
            raise UserInputError("a vocabulary name is required")
        entry = self.store.vocab_entry(name)
        if entry is None:
            raise NotFound(f"no vocabulary entry {name!r}")
        cur = self.peer.current
        if action != "accept":
            if entry.status == "base" or name in BASE_AFFORDANCES:
                raise Conflict(f"{name!r} is a base affordance of the robots' vocabulary; it cannot be {action}ed")
            if name in cur.names:
                raise Conflict(f"{name!r} is an axis of the bundle the robots run (v{cur.version}); "
                               "roll back to a bundle without it first")
        now = time.time_ns()
        note = {"action": action, "by": f"human:{who}", "at_ns": now}
        copied = 0
        if action == "accept":
            if entry.status in ("accepted", "base"):
                raise Conflict(f"{name!r} is already {entry.status}")
            self.store.vocab_upsert(name, status="accepted", provenance={"curated": note, "merged_into": None})
            self._memory(lambda mem: _mem_accept(mem, name, entry))
        elif action == "reject":
            if entry.status == "rejected":
                raise Conflict(f"{name!r} is already rejected")
            self.store.vocab_upsert(name, status="rejected", provenance={"curated": note})
            self._memory(lambda mem: _mem_alias(mem, name, entry, None))
        elif action == "merge":
            into = self._existing_target(target, name)
            note["into"] = into
            self.store.vocab_upsert(name, status="rejected", provenance={"curated": note, "merged_into": into})
            copied = self._copy_labels(name, into, who, "merge")
            self._memory(lambda mem: _mem_alias(mem, name, entry, into))
        else:
            new = self._new_name(target, name)
            note["to"] = new
            status = entry.status if entry.status in ("accepted", "proposed") else "proposed"
            base_prov = {k: v for k, v in entry.provenance.items() if k not in ("memory", "curated")}
            self.store.vocab_upsert(new, antonym=entry.antonym, status=status,
                                    provenance={**base_prov, "renamed_from": name, "curated": note})
            self.store.vocab_upsert(name, status="rejected",
                                    provenance={"curated": note, "merged_into": new, "renamed_to": new})
            copied = self._copy_labels(name, new, who, "rename")
            self._memory(lambda mem: _mem_rename(mem, name, new, entry))
        with self._cand_lock:
            self._cand.clear()  # labels moved between names
        log.info("vocabulary: human:%s %s %s%s", who, action, name, f" → {target}" if target else "")
        out = {"action": action, "name": name, "target": target, "labels_copied": copied}
        got = self.store.vocab_entry(name)
        out["status"] = None if got is None else got.status
        return out

    def _existing_target(self, target: Any, name: str) -> str:
        if not isinstance(target, str) or not target:
            raise UserInputError("merge needs the name to merge into")
        if target == name:
            raise Conflict(f"cannot merge {name!r} into itself")
        t = self.store.vocab_entry(target)
        if t is None:
            raise NotFound(f"no vocabulary entry {target!r} to merge into")
        if t.status == "rejected":
            raise Conflict(f"{target!r} is rejected; merge into a name that is kept")
        return target

    def _new_name(self, target: Any, name: str) -> str:
        if not isinstance(target, str) or not target:
            raise UserInputError("rename needs the new name")
        try:
            new = check_name(target.strip())
        except ValueError as e:
            raise UserInputError(str(e)) from None
        if self.store.vocab_entry(new) is not None:
            raise Conflict(f"{new!r} is already in the vocabulary; merge into it instead")
        return new

    def _copy_labels(self, src: str, dst: str, who: str, action: str) -> int:
        latest: dict[int, Any] = {}
        for lab in self.store.labels(affordance=src):
            latest[lab.crop_id] = lab
        have = {lab.crop_id for lab in self.store.labels(affordance=dst)}
        n = 0
        for crop_id, lab in latest.items():
            if crop_id in have:
                continue
            copy = Label(affordance=dst, value=lab.value, confidence=lab.confidence, oracle=lab.oracle,
                         evidence=lab.evidence, raw_value=lab.raw_value,
                         details={**lab.details, "copied_from": {"label": lab.id, "affordance": src,
                                                                 "action": action, "by": f"human:{who}"}},
                         raw=lab.raw, usage=Usage(attempts=0), template=lab.template)
            try:
                self.store.add_label(crop_id, copy, who=lab.who, created_ns=lab.created_ns)
                n += 1
            except UserInputError:  # the crop was evicted meanwhile
                continue
        return n

    def _memory(self, change: Any) -> None:
        """Apply a curation to the peer's vocabulary memory and store the records it changed."""
        mem = self.peer.vocab
        try:
            changed = change(mem)
        except Exception:  # noqa: BLE001 - the store holds the decision; the memory follows on restart
            log.exception("could not apply the curation to the peer's vocabulary memory")
            return
        for n in changed:
            rec = mem.records.get(n)
            if rec is not None:
                self.store.vocab_upsert(n, provenance={"memory": rec.to_dict()})

    # ------------------------------------------------------------ bundles and the fleet

    def bundles(self) -> dict:
        cur = self.peer.current
        rows = []
        for b in sorted(self.store.bundles(lineage=self.peer.lineage), key=lambda b: (b.version, b.created_ns),
                        reverse=True):
            figs = b.figures or {}
            gate = figs.get("gate") or {}
            metric = gate.get("metric") or "balanced_accuracy"
            changed = gate.get("changed")
            per = []
            for a, f in (gate.get("per_affordance") or {}).items():
                per.append({"affordance": a, "role": "changed" if a == changed else "earlier", "n": f.get("n"),
                            "before": (f.get("before") or {}).get(metric), "after": (f.get("after") or {}).get(metric),
                            "delta_points": f.get("delta_points"), "before_source": f.get("before_source")})
            per.sort(key=lambda r: (r["role"] != "changed", r["affordance"]))
            rolled = figs.get("rolled_back")
            # only accepted bundles were signed and pushed (a rolled-back one was, before its rollback); a
            # refused or undecided candidate carries the version it would have had, and is shown as such
            pushed = b.status == "accepted" or bool(rolled)
            display = ("rolled back" if rolled else b.status if pushed
                       else "refused by the gate, not pushed" if b.status == "rejected" else "undecided, not pushed")
            rows.append({
                "bundle_id": b.bundle_id, "version": b.version, "parent_version": b.parent_version,
                "status": b.status, "display_status": display, "pushed": pushed,
                "version_label": (f"v{b.version}" + (" (rollback)" if figs.get("rollback_of") else "")) if pushed
                else f"candidate for v{b.version}",
                "learner": b.learner, "affordances": b.affordances, "created_ns": b.created_ns,
                "metric": metric, "changed": changed, "per_affordance": per,
                "reasons": list(figs.get("reasons") or gate.get("reasons") or []),
                "labels": (figs.get("labels") or {}).get("n"), "rollback_of": figs.get("rollback_of"),
                "rolled_back": rolled, "current": b.bundle_id == cur.bundle_id,
                "can_push": b.status == "accepted", "can_rollback": b.status == "accepted" and b.version < cur.version,
            })
        return {"current": {"bundle_id": cur.bundle_id, "version": cur.version, "names": cur.names,
                            "lineage": self.peer.lineage},
                "bundles": [r for r in rows if r["pushed"]], "candidates": [r for r in rows if not r["pushed"]]}

    def fleet(self) -> dict:
        now = time.time_ns()
        robots = []
        for robot, f in self.store.fleet().items():
            last = f["last_ack"]
            robots.append({"robot": robot, "bundle_id": f["bundle_id"], "version": f["version"], "kind": f["kind"],
                           "last_ack": last, "age_s": round(max(0, now - int(last["received_ns"])) / 1e9, 1),
                           "acks": f["acks"], "rejected": f["rejected"]})
        cur = self.peer.current
        return {"robots": robots, "current": {"bundle_id": cur.bundle_id, "version": cur.version},
                "pushed": int(self.peer.counters.get("bundles_pushed", 0)),
                "push_failed": int(self.peer.counters.get("push_failed", 0))}

    def _own_accepted(self, bundle_id: Any) -> tuple[Any, bundle_mod.Bundle]:
        if not isinstance(bundle_id, str) or not bundle_id:
            raise UserInputError("bundle_id is required")
        stored = self.store.bundle(bundle_id)
        if stored is None:
            raise NotFound(f"no bundle {bundle_id!r} in the store")
        if stored.status != "accepted" or not stored.packed:
            raise Conflict(f"bundle {bundle_id!r} is {stored.status}; only accepted bundles are pushed")
        if stored.lineage != self.peer.lineage:
            raise Conflict(f"bundle {bundle_id!r} is of lineage {stored.lineage!r}, the peer serves "
                           f"{self.peer.lineage!r}")
        trusted = self.peer.trusted.with_key(self.peer.key.public, "this peer")
        return stored, bundle_mod.verify(stored.packed, trusted)

    def _push(self, b: bundle_mod.Bundle) -> bool:
        before = int(self.peer.counters.get("bundles_pushed", 0))
        self.peer.push(b)  # the peer's own advanced publisher (it counts push_failed itself)
        return int(self.peer.counters.get("bundles_pushed", 0)) > before

    def _must_lead(self, what: str) -> None:
        if not self.peer.leads():
            raise Conflict(f"another peer on this store holds the signing lock of lineage {self.peer.lineage!r}; "
                           f"{what} from that peer's console")

    def push(self, who: str, bundle_id: Any) -> dict:
        """Re-publish an accepted bundle through the peer's publisher (robots refuse one older than theirs)."""
        who = check_who(who)
        _, b = self._own_accepted(bundle_id)
        self._must_lead("push")
        if not self._push(b):
            raise PushFailed(f"the peer could not publish bundle v{b.version}; see its log")
        log.info("human:%s pushed %s", who, b.summary())
        return {"pushed": b.bundle_id, "version": b.version, "rollback": bool(b.manifest.get("rollback"))}

    def rollback(self, who: str, bundle_id: Any) -> dict:
        """Re-issue an older accepted bundle as a signed rollback (same version, ``rollback: true``), store, push.

        The peer then serves it (queryable, and what the learner builds on next), and the
        accepted bundles newer than it are marked ``rejected`` with ``figures.rolled_back``,
        so a restarted peer resumes from the rollback, not from the bundle it replaced.
        """
        who = check_who(who)
        stored, old = self._own_accepted(bundle_id)
        self._must_lead("roll back")
        cur = self.peer.current
        if old.version >= cur.version:
            raise Conflict(f"bundle v{old.version} is not older than the running v{cur.version}; push it instead")
        key = self.peer.key
        rb = bundle_mod.build(old.axes, old.tables, prompts=old.prompts, encoder_fingerprint=old.fingerprint,
                              version=old.version, key=key, lineage=old.lineage,
                              parent_version=old.manifest.get("parent_version"), tau_default=old.tau_default,
                              calibration=old.manifest.get("calibration"), model_onnx=old.model_onnx, rollback=True,
                              extra={"rollback_of": old.bundle_id, "rolled_back_from": cur.bundle_id})
        now = time.time_ns()
        self.store.add_bundle(rb.bundle_id, rb.lineage, rb.version, rb.names,
                              parent_version=old.manifest.get("parent_version"), status="accepted",
                              learner="rollback", packed=rb.pack(),
                              figures={"rollback_of": old.bundle_id, "from": {"bundle_id": cur.bundle_id,
                                                                              "version": cur.version},
                                       "by": f"human:{who}", "at_ns": now})
        for b in self.store.bundles(status="accepted", lineage=rb.lineage):
            if b.version > rb.version:
                self.store.set_bundle_status(b.bundle_id, "rejected", figures={
                    "rolled_back": {"by": f"human:{who}", "at_ns": now, "to": rb.bundle_id, "version": rb.version}})
        self.peer.current = rb  # what the queryable serves and the learner builds on from now
        pushed = self._push(rb)
        log.warning("human:%s rolled back v%d → v%d (%s)%s", who, cur.version, rb.version, rb.bundle_id,
                    "" if pushed else "; the push failed, robots get it by query")
        return {"rollback": rb.bundle_id, "version": rb.version, "rollback_of": old.bundle_id, "pushed": pushed}


# ---------------------------------------------------------------- the peer's vocabulary memory
#
# VocabularyMemory has no public curation methods yet; these mirror what the peer's own
# resume code does with its records (``peer._resume_vocab``). Each returns the names whose
# records changed, which the caller writes back to the store as provenance.

def _support(entry: VocabEntry | None) -> int:
    if entry is None:
        return 0
    prov = entry.provenance
    return int(prov.get("n_crops") or (prov.get("memory") or {}).get("support") or 0)


def _record(mem: Any, name: str, entry: VocabEntry | None) -> NameRecord:
    rec = mem.records.get(name)
    if rec is None:
        prov = entry.provenance if entry is not None else {}
        rec = NameRecord(name, "pending", proposed_by=list(prov.get("proposed_by") or []),
                         first_seen={"source": "console"}, support=int(prov.get("n_crops") or 0),
                         antonym=entry.antonym if entry is not None else None)
        mem.records[name] = rec
        mem._order.append(name)
    return rec


def _mem_accept(mem: Any, name: str, entry: VocabEntry) -> list[str]:
    rec = _record(mem, name, entry)
    rec.status, rec.merged_into, rec.merged_via = "base", None, None
    if name not in mem._known:
        mem._known.append(name)
    return [name]


def _mem_alias(mem: Any, name: str, entry: VocabEntry, into: str | None) -> list[str]:
    rec = _record(mem, name, entry)
    rec.status, rec.merged_into, rec.merged_via = "alias", into, "console" if into else None
    if name in mem._known:
        mem._known.remove(name)
    changed = [name]
    if into is not None and into in mem.records and name not in mem.records[into].aliases:
        mem.records[into].aliases.append(name)
        changed.append(into)
    return changed


def _mem_rename(mem: Any, name: str, new: str, entry: VocabEntry) -> list[str]:
    old = _record(mem, name, entry)
    rec = dataclasses.replace(old, name=new, aliases=[*old.aliases, name], merged_into=None, merged_via=None,
                              _crops=set(old._crops))
    if old.status == "alias":
        rec.status = "pending"
    mem.records[new] = rec
    if new not in mem._order:
        mem._order.append(new)
    if name in mem._known:
        mem._known[mem._known.index(name)] = new
    old.status, old.merged_into, old.merged_via = "alias", new, "console"
    return [name, new]


# ---------------------------------------------------------------- request values

def _int(v: Any, what: str) -> int:
    """An id from a request: an integer in 0..2**63-1 (what SQLite can hold), else 400."""
    if isinstance(v, bool):
        raise UserInputError(f"{what} must be an integer, got {v!r}")
    try:
        n = int(v)
    except (TypeError, ValueError, OverflowError):  # OverflowError: 1e400 arrives as float inf
        raise UserInputError(f"{what} must be an integer, got {_short(v)}") from None
    if not 0 <= n <= SEQ_MAX:
        raise UserInputError(f"{what} must lie in 0..{SEQ_MAX}, got {_short(n)}")
    return n


def _short(v: Any) -> str:
    try:
        r = repr(v)
    except ValueError:  # an int beyond Python's str() digit limit
        return "a huge integer"
    return r if len(r) <= 40 else r[:37] + "..."


def _value(v: Any) -> int:
    if v in (1, "1", "y", "yes", True):
        return 1
    if v in (0, "0", "n", "no", False):
        return 0
    raise UserInputError(f"value must be y/n (or 1/0), got {v!r}")
