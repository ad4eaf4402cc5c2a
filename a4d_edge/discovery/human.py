"""The human oracle: a person answers yes/no in a terminal, and the ``a4d-edge label`` session.

A person is the oracle of last resort and the slowest, so the session asks first about
the crops the robot was least sure of (:meth:`DiscoveryStore.crops_to_label`) and writes
each answer to the store the moment it is given: quitting, closing stdin or Ctrl-C loses
nothing already answered. People are not asked to invent vocabularies here, so
:meth:`HumanOracle.propose` always declines.
"""

from __future__ import annotations

import getpass
import hashlib
import logging
import os
import re
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import UserInputError
from ..fsutil import atomic_write_bytes
from ..vocabulary import antonym_of, check_name
from .oracles.base import Crop, Label, OracleCannotAnswer, OracleUnavailable, Proposal, Usage

if TYPE_CHECKING:
    from .store import DiscoveryStore

log = logging.getLogger("a4d_edge.discovery.human")

InputFn = Callable[[str], str]
OutputFn = Callable[[str], None]

# What counts as an answer (lower-cased, stripped).
YES = ("y", "yes")
NO = ("n", "no")
SKIP = ("s", "skip")
QUIT = ("q", "quit")
LABEL_STATUSES = ("accepted", "proposed", "base")  # vocabulary entries worth asking about
_WHO_RE = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")


class HumanQuit(OracleUnavailable):
    """The person quit (``q``) or stdin ended: ask again in a later session, not never."""


def default_who() -> str:
    try:
        return check_who(getpass.getuser())
    except (UserInputError, KeyError, OSError):
        return "operator"


def check_who(who: str) -> str:
    """The ``<who>`` in ``human:<who>``: one short word, so oracle names stay greppable."""
    if not isinstance(who, str) or not _WHO_RE.match(who):
        raise UserInputError(f"--who must be a short name (letters, digits, _ . @ -), got {who!r}")
    return who


class HumanOracle:
    """Asks a person: the crop is saved as PNG (when ``image_dir`` is set) and its path shown.

    ``input_fn(prompt)`` returns one answer line and raises ``EOFError`` when input ends
    (the builtin ``input`` does); ``output_fn`` shows a line. Unclear answers are asked
    again up to ``max_retries`` times, then the question counts as skipped.
    """

    def __init__(self, input_fn: InputFn = input, output_fn: OutputFn = print, who: str | None = None, *,
                 image_dir: str | os.PathLike | None = None, antonyms: dict[str, str] | None = None,
                 max_retries: int = 5):
        self.who = check_who(who) if who is not None else default_who()
        self.name = f"human:{self.who}"
        self.input_fn = input_fn
        self.output_fn = output_fn
        self.image_dir = None if image_dir is None else Path(image_dir)
        self.antonyms = dict(antonyms or {})
        self.max_retries = max(1, int(max_retries))
        self.gone = False  # set once the person quit or input ended

    def propose(self, crop: Crop, task: str | None, known: Sequence[str]) -> Proposal:
        raise OracleCannotAnswer("people are not asked to propose vocabularies in the terminal")

    def save_image(self, crop: Crop) -> Path | None:
        """The crop as a PNG in ``image_dir`` (once per crop); None without an ``image_dir``."""
        if self.image_dir is None:
            return None
        import cv2
        import numpy as np

        stem = (f"crop{crop.crop_id}" if crop.crop_id is not None
                else f"crop_{hashlib.sha256(crop.jpeg).hexdigest()[:12]}")
        path = self.image_dir / f"{stem}.png"
        if not path.exists():
            bgr = cv2.imdecode(np.frombuffer(crop.jpeg, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise OracleCannotAnswer(f"crop {crop.crop_id}: the JPEG does not decode, nothing to show")
            ok, png = cv2.imencode(".png", bgr)
            if not ok:
                raise OracleCannotAnswer(f"crop {crop.crop_id}: could not encode a PNG")
            atomic_write_bytes(path, png.tobytes())
        return path

    def label(self, crop: Crop, affordance: str, *, prob: float | None = None,
              antonym: str | None = None) -> Label:
        """Show the crop and the question, wait for y/n (s: skip → OracleCannotAnswer, q/EOF → HumanQuit)."""
        if self.gone:
            raise HumanQuit(f"{self.name} has left this session")
        antonym = antonym or self.antonyms.get(affordance) or antonym_of(affordance)
        path = self.save_image(crop)
        what = f"crop {crop.crop_id}" if crop.crop_id is not None else "crop"
        extra = [f"detector: {crop.detector_label}"] if crop.detector_label else []
        if crop.task:
            extra.append(f"task: {crop.task}")
        self.output_fn(f"{what}: {path if path is not None else '(image not saved)'}"
                       + (f"  [{', '.join(extra)}]" if extra else ""))
        self.output_fn(f"Is this object {affordance} for the robot? (antonym: {antonym})")
        if prob is not None:
            self.output_fn(f"  robot's probability of {affordance}: {prob:.3f}")
        t0 = time.monotonic()
        for _ in range(self.max_retries):
            try:
                raw = self.input_fn("  answer [y]es / [n]o / [s]kip / [q]uit: ")
            except EOFError:
                self.gone = True
                raise HumanQuit("input ended") from None
            answer = raw.strip().lower()
            if answer in YES or answer in NO:
                value = 1 if answer in YES else 0
                details: dict = {"answer": answer[0], "robot_prob": prob, "antonym": antonym}
                if path is not None:
                    details["image"] = str(path)
                return Label(affordance=affordance, value=value, confidence="high", oracle=self.name,
                             evidence=f"{self.who} answered {'yes' if value else 'no'} in the terminal",
                             raw_value=value, details=details, raw=raw,
                             usage=Usage(latency_s=time.monotonic() - t0))
            if answer in SKIP:
                raise OracleCannotAnswer(f"{self.name} skipped {what} for {affordance}")
            if answer in QUIT:
                self.gone = True
                raise HumanQuit(f"{self.name} quit")
            self.output_fn(f"  please answer y, n, s or q (got {raw.strip()!r})")
        raise OracleCannotAnswer(f"{self.name} gave no usable answer for {what}")


# ---------------------------------------------------------------- the label session

@dataclass
class LabelSession:
    """What one ``a4d-edge label`` run did."""

    store: str
    out_dir: str
    affordances: list[str]
    asked: int = 0
    yes: int = 0
    no: int = 0
    skipped: int = 0
    quit: bool = False
    label_ids: list[int] = field(default_factory=list)

    @property
    def labelled(self) -> int:
        return self.yes + self.no


def plan_affordances(store: DiscoveryStore, affordances: Sequence[str] | None,
                     need: int) -> list[tuple[str, int | None]]:
    """Which affordances to ask about and how many labels each still wants (None: every crop).

    Named affordances must be in the store's vocabulary (not rejected) or scored by some
    robot; by default every accepted/proposed/base entry with fewer than ``need`` labels
    (the robots' own names when the vocabulary is still empty).
    """
    vocab = {e.name: e for e in store.vocab()}
    counts = store.label_counts()
    if affordances:
        seen = set(store.affordances_seen())
        plan: list[tuple[str, int | None]] = []
        for name in dict.fromkeys(affordances):
            try:
                check_name(name)
            except ValueError as e:
                raise UserInputError(str(e)) from None
            entry = vocab.get(name)
            if entry is not None and entry.status == "rejected":
                raise UserInputError(f"affordance {name!r} was rejected from the vocabulary"
                                     + (f" (merged into {entry.provenance['merged_into']!r})"
                                        if entry.provenance.get("merged_into") else ""))
            if entry is None and name not in seen:
                known = sorted({n for n, e in vocab.items() if e.status in LABEL_STATUSES} | seen)
                raise UserInputError(f"unknown affordance {name!r} in {store.path}; known: "
                                     + (", ".join(known) if known else "none yet"))
            plan.append((name, None))
        return plan
    names = [e.name for e in vocab.values() if e.status in LABEL_STATUSES] or store.affordances_seen()
    out: list[tuple[str, int | None]] = []
    for name in names:
        have = sum(counts.get(name, {}).values())
        if have < need:
            out.append((name, need - have))
    return out


def run_label(store_path: str | os.PathLike, *, affordances: Sequence[str] | None = None, limit: int | None = None,
              who: str | None = None, out_dir: str | os.PathLike | None = None, need: int = 20,
              input_fn: InputFn = input, output_fn: OutputFn = print) -> LabelSession:
    """The ``a4d-edge label`` loop: ask, write each answer at once, stop at q, EOF or ``limit`` questions."""
    from .store import DiscoveryStore, is_database_url

    if limit is not None and limit < 0:
        raise UserInputError(f"--limit must be >= 0, got {limit}")
    if need < 1:
        raise UserInputError(f"--need must be >= 1, got {need}")
    path: str | Path = str(store_path) if is_database_url(store_path) else Path(store_path)  # or a URL
    if isinstance(path, Path) and not path.is_file():
        raise UserInputError(f"{path}: no such discovery store")
    with DiscoveryStore(path, create=False) as store:
        plan = plan_affordances(store, affordances, need)
        out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="a4d-label-"))
        out.mkdir(parents=True, exist_ok=True)
        antonyms = {e.name: e.antonym for e in store.vocab() if e.antonym}
        oracle = HumanOracle(input_fn, output_fn, who, image_dir=out, antonyms=antonyms)
        session = LabelSession(store=str(store.path), out_dir=str(out), affordances=[a for a, _ in plan])
        if not plan:
            output_fn(f"nothing to label in {store.path}: every affordance has at least {need} labels")
            return session
        output_fn(f"labelling as {oracle.name}; crops are saved under {out}")
        for affordance, wanted in plan:
            room = None if limit is None else limit - session.asked
            if room is not None and room <= 0:
                break
            n = wanted if room is None else (room if wanted is None else min(wanted, room))
            for crop in store.crops_to_label(affordance, n):
                session.asked += 1
                output_fn(f"\n[{session.asked}] {affordance}")
                try:
                    label = oracle.label(crop.to_oracle_crop(), affordance, prob=crop.prob_of(affordance))
                except HumanQuit:
                    session.quit = True
                    break
                except OracleCannotAnswer as e:
                    log.debug("skipped: %s", e)
                    session.skipped += 1
                    continue
                session.label_ids.append(store.add_label(crop.id, label, who=oracle.who))
                if label.value:
                    session.yes += 1
                else:
                    session.no += 1
            if session.quit:
                break
        output_fn(f"\nlabelled {session.labelled} (yes {session.yes}, no {session.no}), skipped {session.skipped}"
                  f"{', quit' if session.quit else ''}; stored in {store.path}")
    return session
