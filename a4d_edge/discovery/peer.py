"""The discovery peer process: uncertain crops in, oracle answers and signed bundles out.

Threads, each with one job, so that nothing slow runs in a Zenoh callback:

- **callbacks** only copy the sample into a bounded queue (full → counted, dropped); crops go
  into a queue bounded in items, bytes and per robot, served robot by robot (``intake.py``);
- **intake** validator threads check each uncertain message (attachment, encoder, embedding
  size, a JPEG that really decodes) or count why not, and one writer commits them to the store
  in groups (a transaction per ``intake.commit_max`` crops or ``intake.commit_ms``); acks have
  their own thread;
- **labeler** asks the oracles for proposals (the vocabulary grows from them) and for
  labels of the affordances being learned, and sends each answer straight back to the
  robot on ``a4d/<robot>/resolution/<cam>`` (the fallback, within seconds);
- **learner** builds a candidate once an affordance has enough labels and its evidence
  has grown since the last look, asks the gate for a verdict with a bound
  (``gate.py``), asks for more labels when the evidence is short, and signs and pushes
  what passes — everything accepted in one pass as one bundle;
- **status** refreshes the snapshot the status queryable answers with.

State lives in the store (``store/``, an SQLite file or a PostgreSQL database): a restart
resumes from it, and the accepted bundle it serves is the newest accepted one of its lineage.
Several peers may share one PostgreSQL store: each crop is stored once, each is labelled by the
peer holding its lease, and only the peer holding the lineage's lock learns, signs and pushes
(the others serve the newest accepted bundle and take the lock over when its holder dies). See
``docs/discovery.md``.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import json
import logging
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from a4d_edge import bundle as bundle_mod
from a4d_edge import contract, schema
from a4d_edge.bundle import Bundle
from a4d_edge.errors import ConfigError, InputKind, InputRejected, UserInputError
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.learning.calibration import replace_axis, replace_tables, table_row
from a4d_edge.learning.data import LabelledSet
from a4d_edge.ratelog import RateLimitedLog
from a4d_edge.vocabulary import BASE_AFFORDANCES, AffordancePrompt

from .config import DiscoveryConfig
from .gate import INSUFFICIENT, balanced_lower_bound, balanced_with_bound, z_value
from .intake import CropIntake, Pending, ValidCrop
from .learn import Candidate, learn_affordance
from .oracles import Label, Oracle, OracleCannotAnswer, OracleChain, OracleUnavailable
from .store import AUDIT, DiscoveryStore
from .vocab import VocabularyMemory

log = logging.getLogger("a4d_edge.discovery.peer")

_STOP = object()
ACK_MAX_BYTES = 64 << 10  # an a4d.ack/v1 message is well under 8 KiB; larger ones are refused unread


@dataclass
class _Sample:
    kind: str  # "uncertain" | "ack"
    key: str
    payload: bytes
    attachment: bytes | None
    received_ns: int


class DiscoveryPeer:
    def __init__(self, cfg: DiscoveryConfig, oracle: Oracle | None = None):
        self.cfg = cfg
        self.started = time.monotonic()
        if not cfg.key:
            raise ConfigError("key: the peer needs its private signing key (a4d-edge keys new) to sign bundles")
        self.key = SigningKey.load(cfg.key)
        self.trusted = TrustedKeys.load(cfg.trusted_keys) if cfg.trusted_keys else TrustedKeys()
        self.store = DiscoveryStore(cfg.store, max_crops=cfg.max_crops, keep_acks=cfg.keep_acks)
        self.current = self._resume_bundle()
        self._reference = (bundle_mod.verify(bundle_mod.read(cfg.reference_bundle),
                                             self.trusted.with_key(self.key.public, "this peer"))
                           if cfg.reference_bundle else None)
        self.lineage = self.current.lineage
        self._leader = self.store.leader_lock(self.lineage, owner=cfg.peer)  # who learns, signs and pushes
        self.encoder = cfg.encoder or self.current.fingerprint
        self.dim = self.current.axes.dim
        self.tau = cfg.tau if cfg.tau is not None else self.current.tau_default
        self.counters: collections.Counter[str] = collections.Counter()
        self._counter_lock = threading.Lock()
        self._oracle = oracle
        self._backbone: Any = None
        self.vocab = self._resume_vocab()
        self._batch_seen = 0
        # affordance → {"labels": at the last attempt, "objects": at the last look, "looks": spent since it was
        # last accepted, "verdict", "evidence"}; looks are counted again from the store after a restart
        self._attempts: dict[str, dict] = {}
        self._wanted: dict[str, float] = {}  # affordances short of evidence → when more labels were last asked for
        self._last_refit = float("-inf")  # monotonic time of the last pass that tried refits (one window, one bundle)
        self._drift_warned: set[tuple[str, int]] = set()
        self._recent: collections.deque[dict] = collections.deque(maxlen=20)  # the last candidates, for status
        self._accepted: dict[str, dict] = {}  # affordance → {"first", "last"} accepted candidates (this run)
        self._stop = threading.Event()
        # crops: a fair bounded queue, validator threads and group commits (intake.py)
        self._refusals = RateLimitedLog(log, cfg.refusal_log_interval_s)  # one WARNING per kind per interval
        self._summary = _Summary(log, cfg.summary_interval_s)  # the periodic one-line INFO summary
        self._intake = CropIntake(cfg.intake, self.store, self._validate_logged, self.count, self._enqueue_label,
                                  self._stop)
        self._ack_q: queue.Queue[Any] = queue.Queue(maxsize=cfg.intake.ack_queue)  # acks never crowd out crops
        self._pushed: dict[str, int] = {}  # bundle id → version of bundles this peer served (acks must name one)
        self._label_q: queue.Queue[Any] = queue.Queue(maxsize=cfg.labeling.queue)
        # crops the oracle was unavailable for, oldest first: asked again once it answers (bounded)
        self._deferred: collections.OrderedDict[int, None] = collections.OrderedDict()
        # crops whose discovery ran to an end in this run (answered or not), the newest few thousand
        self._asked: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._asked_max = max(4096, 4 * cfg.labeling.queue)
        self._labelling: set[int] = set()  # crops a labeller worker is asking about now
        self._label_lock = threading.Lock()  # _deferred, _asked, _labelling: shared by the labeller workers
        self._vocab_lock = threading.RLock()
        self._threads: list[threading.Thread] = []
        self._decl: list[Any] = []
        self._status: dict = {}
        self._status_lock = threading.Lock()
        self._bundle_lock = threading.Lock()
        self.session: Any = None
        log.info("peer %s: store %s, serving %s; oracles %s; learner %s (min %d labels)", cfg.peer, cfg.store,
                 self.current.summary(), cfg.oracles, cfg.learn.learner, cfg.learn.min_labels)
        if cfg.learn.learner == "text":  # what the text learner would break, said at start (docs/discovery.md)
            from a4d_edge.learning.text_learner import startup_warnings

            for w in startup_warnings(cfg.learn.text, self.backbone(), self.current.axes, self.current.prompts):
                log.warning("text learner: %s", w)

    # ------------------------------------------------------------ state at start

    def _resume_bundle(self) -> Bundle:
        """The newest accepted bundle in the store, else the configured base bundle."""
        own = TrustedKeys([self.key.public], {self.key.key_id: "this peer"})
        base = None
        if self.cfg.base_bundle:
            path = Path(self.cfg.base_bundle)
            if not path.exists():
                raise ConfigError(f"base_bundle {path} does not exist")
            base = bundle_mod.verify(bundle_mod.read(path), self.trusted.with_key(self.key.public, "this peer"))
        lineage = base.lineage if base is not None else "base"
        stored = self.store.latest_accepted(lineage)
        if stored is not None and stored.packed and (base is None or stored.version > base.version):
            b = bundle_mod.verify(stored.packed, own)
            log.info("resuming from the store: %s", b.summary())
            return b
        if base is None:
            raise ConfigError("base_bundle: the peer needs the bundle the robots start from "
                              "(e.g. models/default/bundle.a4db) when its store has none")
        if self.store.bundle(base.bundle_id) is None:
            try:
                self.store.add_bundle(base.bundle_id, base.lineage, base.version, base.names,
                                      parent_version=base.manifest.get("parent_version"), status="accepted",
                                      learner="base", figures={"source": str(self.cfg.base_bundle)},
                                      packed=base.pack())
            except UserInputError:  # another peer sharing the store recorded it meanwhile
                if self.store.bundle(base.bundle_id) is None:
                    raise
        return base

    def _resume_vocab(self) -> VocabularyMemory:
        names = list(dict.fromkeys([*BASE_AFFORDANCES, *self.current.names]))
        mem = VocabularyMemory(base=names, config=self.cfg.vocab, text_embed=self._text_embed_fn())
        for entry in self.store.vocab():
            rec = entry.provenance.get("memory")
            if entry.name in mem.records or not isinstance(rec, dict):
                continue
            try:  # a name learned in an earlier run rejoins the memory as it was
                mem.records[entry.name] = type(mem.records[names[0]])(**rec)
                mem._order.append(entry.name)
                if rec.get("status") == "base":
                    mem._known.append(entry.name)
            except (TypeError, KeyError):
                log.warning("vocabulary entry %s has unreadable provenance; skipped", entry.name)
        for n in names:
            if self.store.vocab_entry(n) is None:
                self.store.vocab_upsert(n, mem.antonym(n)[0], "base", {"source": "bundle" if n in self.current.names
                                                                       else "base vocabulary"})
        return mem

    def _text_embed_fn(self):
        if not self.cfg.model.arch:
            return None

        def embed(texts: list[str]) -> np.ndarray:
            return self.backbone().text_embeddings(list(texts))
        return embed

    def backbone(self) -> Any:
        """The workstation's copy of the model (text tower), loaded on first use."""
        if self._backbone is None:
            if not self.cfg.model.arch:
                raise ConfigError("model.arch: the text learner and synonym merging need the model's text tower")
            from a4d_edge.backbone import ModelSpec, load_backbone

            self._backbone = load_backbone(ModelSpec(arch=self.cfg.model.arch, weights=self.cfg.model.weights or None,
                                                     config_file=self.cfg.model.model_config or None))
            fp = self._backbone.encoder_fingerprint()
            if fp != self.encoder:
                raise ConfigError(f"model {self.cfg.model.arch} has encoder {fp[:16]}, the robots run "
                                  f"{self.encoder[:16]}: give the weights the robots' graph was exported from")
        return self._backbone

    @property
    def oracle(self) -> Oracle:
        if self._oracle is None:
            oracles: list[Oracle] = []
            for kind in self.cfg.oracles:
                if kind == "simulator":
                    from a4d_edge.world.oracle import SimulatorOracle as WorldOracle
                    from a4d_edge.world.scenes import SceneConfig

                    from .oracles.simulator import SimulatorOracle

                    sc = self.cfg.simulator
                    scene = SceneConfig(min_objects=sc.min_objects, max_objects=sc.max_objects,
                                        types=tuple(sc.scene_types))
                    world = (WorldOracle.from_dataset(sc.dataset, scene_config=scene) if sc.dataset
                             else WorldOracle(scene_config=scene))
                    oracles.append(SimulatorOracle(world))
                elif kind == "vlm":
                    from .oracles.vlm import VLMOracle

                    oracles.append(VLMOracle(self.cfg.vlm, known_extras=self.vocab.known_names()))
            self._oracle = oracles[0] if len(oracles) == 1 else OracleChain(oracles)
        return self._oracle

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        import zenoh
        import zenoh.ext

        from a4d_edge.zenoh_config import build_config, open_session

        _ = self.oracle  # fail at start, not on the first crop
        zconf = build_config(self.cfg.zenoh)
        zconf.insert_json5("timestamping/enabled", "true")  # the advanced publisher's cache needs it
        if not self.cfg.zenoh.config_file and not any(k.startswith("transport/shared_memory")
                                                      for k in self.cfg.zenoh.extra):
            # every crop is copied out of Zenoh anyway; with shared memory on, the peer maps a 16 MB
            # pool per sender on its host (docs/discovery.md, "A fleet")
            zconf.insert_json5("transport/shared_memory/enabled", "false")
        self.session = open_session(zconf)
        s = self.session
        for robot in self.cfg.robots:
            self._decl.append(s.declare_subscriber(contract.uncertain_key(robot, "*"), self._on_uncertain))
            self._decl.append(s.declare_subscriber(contract.ack_key(robot), self._on_ack))
        key = contract.bundle_key(self.cfg.peer, self.lineage)
        self._bundle_pub = zenoh.ext.declare_advanced_publisher(
            s, key, cache=zenoh.ext.CacheConfig(max_samples=1), encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)
        self._decl.append(s.declare_queryable(key, self._on_bundle_query))
        self._decl.append(s.declare_queryable(contract.peer_status_key(self.cfg.peer), self._on_status_query))
        self._res_pubs: dict[str, Any] = {}
        self._refresh_status()
        workers = self.label_workers()
        loops: list[tuple[str, Callable[[], None]]] = [
            *self._intake.loops(), ("acks", lambda: self._intake_loop(self._ack_q)),
            *((f"labeler-{i}", functools.partial(self._label_loop, sweeper=i == 0)) for i in range(workers)),
            ("learner", self._learn_loop), ("status", self._status_loop)]
        for name, fn in loops:
            t = threading.Thread(target=fn, name=f"a4d-discovery-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        for cid in self.store.crops_to_propose():  # crops stored but not yet asked about (a restart)
            self._enqueue_label(cid)
        self._token = s.liveliness().declare_token(contract.peer_alive_key(self.cfg.peer))
        if self.current.version > 1 or self.store.bundles(status="accepted"):
            self._bundle_pub.put(self.current.pack())
        log.info("peer %s listening for robots %s; bundles on %s", self.cfg.peer, self.cfg.robots, key)

    def close(self) -> None:
        self._stop.set()
        self._intake.close()
        for q in (self._ack_q, self._label_q):
            with contextlib.suppress(queue.Full):  # a full queue's worker sees the stop event instead
                q.put_nowait(_STOP)
        for t in self._threads:
            t.join(timeout=10.0)
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001 - closing anyway
                log.debug("session close", exc_info=True)
        self.store.close()

    def run(self, stop: threading.Event) -> None:
        try:
            self.start()
            stop.wait()
        finally:
            self.close()

    def count(self, kind: str, n: int = 1) -> None:
        with self._counter_lock:
            self.counters[kind] += n

    # ------------------------------------------------------------ callbacks (copy and queue only)

    def _queue_sample(self, kind: str, sample: Any) -> None:
        """Copy the sample into its kind's own bounded queue (acks and crops never crowd each other out)."""
        if kind != "ack":
            self._intake.offer(sample)
            return
        q, full = self._ack_q, "ack_queue_full"
        try:
            if kind == "ack" and len(sample.payload) > ACK_MAX_BYTES:  # not even copied out of Zenoh
                self.count("rejected_ack_too_large")
                return
            att = sample.attachment
            item = _Sample(kind, str(sample.key_expr), sample.payload.to_bytes(),
                           None if att is None else att.to_bytes(), time.time_ns())
            q.put_nowait(item)
            self.count(f"{kind}_received")
        except queue.Full:
            self.count(full)
        except Exception:  # noqa: BLE001 - never let a callback raise
            self.count("callback_failed")

    def _on_uncertain(self, sample: Any) -> None:
        self._queue_sample("uncertain", sample)

    def _on_ack(self, sample: Any) -> None:
        self._queue_sample("ack", sample)

    def _on_bundle_query(self, query: Any) -> None:
        try:
            with self._bundle_lock:
                data = self.current.pack()
            query.reply(contract.bundle_key(self.cfg.peer, self.lineage), data)
        except Exception:  # noqa: BLE001
            self.count("bundle_query_failed")

    def _on_status_query(self, query: Any) -> None:
        try:
            with self._status_lock:
                msg = self._status
            query.reply(contract.peer_status_key(self.cfg.peer), json.dumps(msg).encode())
        except Exception:  # noqa: BLE001
            self.count("status_query_failed")

    # ------------------------------------------------------------ intake

    def _intake_loop(self, q: queue.Queue[Any] | None = None) -> None:
        """Drain one intake queue (the ack thread drains ``_ack_q``; crops go through ``intake.py``)."""
        q = self._ack_q if q is None else q
        while not self._stop.is_set():
            item = q.get()
            if item is _STOP:
                break
            try:
                if item.kind == "uncertain":
                    crop_id, new = self.ingest(item.key, item.payload, item.attachment, item.received_ns)
                    if new:
                        self._enqueue_label(crop_id)
                else:
                    self._ingest_ack(item.key, item.payload)
            except InputRejected as e:
                self.count(f"rejected_{e.kind}")
                self.refused(e, f"a {item.kind} message", item.key)
            except Exception:  # noqa: BLE001 - one message never stops the peer
                self.count("intake_failed")
                log.exception("intake of a %s message failed", item.kind)

    def ingest(self, key: str, payload: bytes, attachment: bytes | None, received_ns: int) -> tuple[int, bool]:
        """Validate one uncertain crop and commit it; :class:`InputRejected` names what was wrong."""
        crop = self.validate_crop(Pending("", key, payload, attachment, received_ns))
        crop_id, new = self.store.add_crop(crop.jpeg, crop.meta, crop.embedding, received_ns)
        self.count("stored" if new else "duplicate")
        if new:
            log.debug("stored crop %d from %s/%s seq %s (%s)", crop_id, crop.meta["robot"], crop.meta["camera"],
                      crop.meta["seq"], crop.meta.get("reason", "uncertain"))
        return crop_id, new

    def refused(self, e: InputRejected, what: str, key: str) -> None:
        """A WARNING per kind of refused message naming the reason, rate-limited (status counts every one)."""
        self._refusals.warn(e.kind, "refused %s on %s as rejected_%s: %s", what, key, e.kind, e.detail)

    def _validate_logged(self, item: Pending) -> ValidCrop:
        try:
            return self.validate_crop(item)
        except InputRejected as e:
            self.refused(e, "an uncertain crop", item.key)
            raise

    def validate_crop(self, item: Pending) -> ValidCrop:
        """Every check of one uncertain crop (:class:`InputRejected` names what was wrong), nothing stored.

        What it returns holds the JPEG bytes, the attachment without its embedding and the
        embedding as float32; the decoded pixels are dropped inside the check.
        """
        lim = self.cfg.intake
        key, payload, attachment = item.key, item.payload, item.attachment
        try:
            robot, camera = contract.parse_robot_camera(key, "uncertain")
        except ValueError as e:
            raise InputRejected(InputKind.BAD_KEY, str(e)) from None
        if attachment is None:
            raise InputRejected(InputKind.NO_ATTACHMENT, f"uncertain crop on {key} has no attachment")
        if len(payload) > lim.max_payload_bytes or len(attachment) > lim.max_attachment_bytes:
            raise InputRejected(InputKind.TOO_LARGE, f"{len(payload)}-byte crop / {len(attachment)}-byte attachment")
        try:
            meta = schema.validate(schema.UNCERTAIN, json.loads(attachment))
        except (ValueError, UnicodeDecodeError, RecursionError) as e:
            raise InputRejected(InputKind.BAD_ATTACHMENT, f"{key}: {e}") from None
        if meta["robot"] != robot or meta["camera"] != camera:
            raise InputRejected(InputKind.KEY_MISMATCH, f"attachment says {meta['robot']}/{meta['camera']}, key {key}")
        if meta["encoder"] != self.encoder:
            raise InputRejected(InputKind.WRONG_ENCODER,
                                f"crop embedded by encoder {meta['encoder']}, this peer learns for "
                                f"{self.encoder}: the robot runs another model than the peer's bundles are for; "
                                "give the peer the robot's bundle (base_bundle) or run the peer's model on the robot")
        with np.errstate(over="ignore"):  # 1e300 becomes inf in float32: refused just below, not a warning
            emb = np.asarray(meta["embedding"], dtype=np.float32)
        if emb.shape != (self.dim,):
            raise InputRejected(InputKind.WRONG_DIM, f"embedding of {emb.size} values, the encoder gives {self.dim}")
        if not np.isfinite(emb).all() or not np.any(emb):  # 1e300 is inf in float32; zeros have no direction
            raise InputRejected(InputKind.BAD_EMBEDDING, "embedding is all zeros or not finite in float32")
        self._check_crop_image(payload)
        meta.pop("embedding", None)  # kept as float32 only
        return ValidCrop(payload, meta, emb, item.received_ns)

    def _check_crop_image(self, payload: bytes) -> None:
        """The crop is a whole JPEG within the size limits: the runtime's bounded decode, header first.

        An image bomb (a few hundred bytes declaring 20000×20000) is ``too_large`` from its
        header, before a pixel is allocated; another format, a truncated or undecodable JPEG
        is ``bad_jpeg``; a side under ``intake.min_side_px`` is ``too_small`` (header too).
        """
        from a4d_edge.bounded_decode import SIZE_KINDS, ImageLimits, decode_bounded

        lim = self.cfg.intake
        limits = ImageLimits(max_payload_bytes=lim.max_payload_bytes, max_pixels=lim.max_pixels,
                             max_side=lim.max_side, max_aspect=lim.max_aspect_ratio)
        small: list[tuple[int, int]] = []

        def no_decode_if_small(w: int, h: int) -> int:
            if min(w, h) < lim.min_side_px:
                small.append((w, h))
                return 0  # bounded_decode.NOT_DECODED
            return 1

        try:
            decode_bounded(payload, "jpeg", limits, choose_scale=no_decode_if_small)
        except InputRejected as e:
            if e.kind in SIZE_KINDS or e.kind == InputKind.PAYLOAD_TOO_LARGE:
                raise InputRejected(InputKind.TOO_LARGE, f"{e.kind}: {e.detail}") from None
            raise InputRejected(InputKind.BAD_JPEG, f"{e.kind}: {e.detail}") from None
        if small:
            raise InputRejected(InputKind.TOO_SMALL, f"crop of {small[0][0]}x{small[0][1]} px")

    def _served(self, bundle_id: str, version: int | None) -> bool:
        """Whether this peer served bundle ``bundle_id`` at ``version`` (accepted, or accepted then rolled back)."""
        if self._pushed.get(bundle_id) == version:
            return True
        b = self.store.bundle_meta(bundle_id)
        if b is None or b.version != version or not (b.status == "accepted" or "rolled_back" in b.figures):
            return False
        self._pushed[bundle_id] = b.version
        return True

    def _ingest_ack(self, key: str, payload: bytes) -> None:
        """Store one ack, bound to the key it came on and to bundles this peer served.

        The ack's ``robot`` must be its key's robot (``key_mismatch``), and both the bundle it
        decided and the one it says it runs must be bundles this peer served, at their version
        (``unknown_bundle``): a forged ack cannot make the fleet show a robot running a v999
        that does not exist. An ack about another sender's bundle is refused the same way.
        """
        try:
            robot = contract.parse_ack_robot(key)
        except ValueError as e:
            raise InputRejected(InputKind.BAD_KEY, str(e)) from None
        try:
            ack = json.loads(payload)
        except (ValueError, UnicodeDecodeError, RecursionError):
            raise InputRejected(InputKind.BAD_ACK, f"ack of {len(payload)} bytes is not JSON") from None
        try:
            schema.validate(schema.ACK, ack)
        except schema.SchemaError as e:
            raise InputRejected(InputKind.BAD_ACK, str(e)) from None
        if ack["robot"] != robot:
            raise InputRejected(InputKind.KEY_MISMATCH, f"ack says robot {ack['robot'][:64]!r}, its key {key[:200]!r}")
        active = ack["active"]
        if ack["bundle_id"] is not None and not self._served(ack["bundle_id"], ack["version"]):
            raise InputRejected(InputKind.UNKNOWN_BUNDLE, f"ack from {robot} decides bundle {ack['bundle_id'][:32]!r} "
                                f"v{ack['version']}, which this peer never served")
        if active["kind"] != "builtin" and not self._served(active["id"], active["version"]):
            raise InputRejected(InputKind.UNKNOWN_BUNDLE, f"ack from {robot} says it runs {active['id'][:32]!r} "
                                f"v{active['version']}, which this peer never served")
        self.store.add_ack(ack)
        self.count("acks")
        log.info("robot %s %s bundle v%s%s", ack.get("robot"), "accepted" if ack.get("accepted") else "refused",
                 ack.get("version"), "" if ack.get("accepted") else f" ({ack.get('reason')}: {ack.get('detail')})")

    # ------------------------------------------------------------ labelling

    def _enqueue_label(self, crop_id: int) -> None:
        try:
            self._label_q.put_nowait(crop_id)
        except queue.Full:
            self.count("label_queue_full")  # the crop is stored; a restart or a later sweep picks it up

    def learning_targets(self) -> list[str]:
        """Names the peer is collecting labels for: known or pending names the bundle does not have yet."""
        have = set(self.current.names)
        with self._vocab_lock:
            names = [*self.vocab.known_names(), *self.vocab.pending_names()]
        return [n for n in dict.fromkeys(names) if n not in have]

    def label_workers(self) -> int:
        """Labeller threads: ``labeling.workers``, or (0) as many requests as the oracle serves at once."""
        n = self.cfg.labeling.workers
        return n if n > 0 else max(1, int(getattr(self.oracle, "concurrency", 1)))

    def _label_loop(self, sweeper: bool = True) -> None:
        """Crops through the oracles, one per worker at a time; none is lost to an oracle that is down.

        A crop the oracle is unavailable for (timeout, refused connection, 5xx, 429, a broken
        reply body) waits in ``_deferred`` and the loop backs off (1, 2, 4 … s, at most
        ``labeling.retry_max_s``), trying the next crop — or, when idle, the oldest waiting one —
        as a probe. The first answer puts every waiting crop back in the queue. When idle, a
        sweep every ``labeling.sweep_s`` (by the first worker) queues stored crops that were never
        asked about. With several workers, a crop another worker is asking about is skipped.
        """
        cfg = self.cfg.labeling
        delay = 0.0  # the current back-off; 0 while the oracle answers
        next_sweep = time.monotonic() + cfg.sweep_s
        while not self._stop.is_set():
            try:
                item = self._label_q.get(timeout=1.0)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is None:  # idle
                with self._label_lock:
                    item = self._deferred.popitem(last=False)[0] if self._deferred else None
                if item is not None:
                    pass
                elif sweeper and time.monotonic() >= next_sweep:
                    next_sweep = time.monotonic() + cfg.sweep_s
                    self._sweep()
                    continue
                else:
                    continue
            crop_id = int(item)
            with self._label_lock:
                if crop_id in self._labelling:
                    continue  # queued twice (intake and sweep); the other worker has it
                self._labelling.add(crop_id)
            try:
                if not self._claim(crop_id):
                    self._mark_asked(crop_id)  # another peer asks about it
                    continue
                try:
                    self.discover(crop_id)
                finally:
                    if self.store.shared:
                        self.store.release_crop(crop_id, self.cfg.peer)
            except OracleUnavailable as e:
                self.count("oracle_unavailable")
                self._defer(crop_id)
                if not delay:
                    log.warning("oracle unavailable (%s); crops wait and are asked again when it answers", e)
                delay = min(cfg.retry_max_s, max(1.0, 2 * delay))
                self._stop.wait(delay)
                continue
            except Exception:  # noqa: BLE001 - one crop never stops the peer
                self.count("label_failed")
                log.exception("discovery for crop %s failed", crop_id)
            finally:
                with self._label_lock:
                    self._labelling.discard(crop_id)
            self._mark_asked(crop_id)
            if delay:
                delay = 0.0
                n = self._requeue_deferred()
                log.info("oracle answers again; %d waiting crop(s) queued again", n)

    def _mark_asked(self, crop_id: int) -> None:
        """Remember that ``crop_id`` was asked about (bounded: the oldest are forgotten, the sweep may ask again)."""
        with self._label_lock:
            self._asked[crop_id] = None
            self._asked.move_to_end(crop_id)
            while len(self._asked) > self._asked_max:
                self._asked.popitem(last=False)

    def _claim(self, crop_id: int) -> bool:
        """In a store peers share: take the crop's lease, so no other peer asks about it meanwhile."""
        if not self.store.shared:
            return True
        if self.store.claim_crop(crop_id, self.cfg.peer, self.cfg.labeling.lease_s):
            return True
        self.count("claimed_elsewhere")
        return False

    def _defer(self, crop_id: int) -> None:
        with self._label_lock:
            self._deferred[crop_id] = None
            self._deferred.move_to_end(crop_id)
            while len(self._deferred) > self.cfg.labeling.queue:  # the oldest go; the sweep finds them later
                self._deferred.popitem(last=False)
                self.count("deferred_dropped")

    def _requeue_deferred(self) -> int:
        n = 0
        with self._label_lock:
            while self._deferred:
                crop_id = next(iter(self._deferred))
                try:
                    self._label_q.put_nowait(crop_id)
                except queue.Full:
                    break
                del self._deferred[crop_id]
                n += 1
        self.count("requeued", n)
        return n

    def _sweep(self) -> None:
        """Queue stored crops never asked about in this run (dropped by a full queue or the deferral bound)."""
        if not self.cfg.labeling.propose:
            return  # without proposals the store cannot tell an unasked crop from an answered one
        room = self._label_q.maxsize - self._label_q.qsize()
        stored = self.store.crops_to_propose()
        with self._label_lock:
            todo = [c for c in stored if c not in self._asked and c not in self._deferred and c not in self._labelling]
        for crop_id in reversed(todo[:room]):  # oldest first
            self._enqueue_label(crop_id)
        if todo:
            self.count("swept", min(len(todo), room))

    def discover(self, crop_id: int) -> list[Label]:
        """One crop through the oracles: proposal → vocabulary → labels → resolutions."""
        stored = self.store.crop(crop_id)
        crop = stored.to_oracle_crop()
        cfg = self.cfg.labeling
        if cfg.propose and not self.store.proposals(crop_id=crop_id):
            try:
                with self._vocab_lock:
                    known = self.vocab.known_names()
                proposal = self.oracle.propose(crop, stored.task, known)
                self.store.add_proposal(crop_id, proposal)
                self._observe(proposal.affordances, proposal.oracle, crop_id)
            except OracleCannotAnswer as e:
                self.count("proposal_unanswered")
                log.debug("no proposal for crop %d: %s", crop_id, e)
        targets = self.learning_targets() + list(self._wanted)
        if stored.reason == AUDIT and cfg.label_audit:  # a random confident crop: the unbiased evidence
            targets += [n for n in stored.names if n in self.current.names]
        elif cfg.label_uncertain:
            targets += [n for n, u in zip(stored.names, stored.uncertain, strict=True) if u and n in self.current.names]
        done = {lab.affordance for lab in self.store.labels(crop_id=crop_id)}
        labels = []
        for name in [t for t in dict.fromkeys(targets) if t not in done][: cfg.max_labels_per_crop]:
            try:
                lab = self.oracle.label(crop, name)
            except OracleCannotAnswer as e:
                self.count("label_unanswered")
                log.debug("no label for crop %d / %s: %s", crop_id, name, e)
                continue
            self.store.add_label(crop_id, lab)
            self.count("labels")
            labels.append(lab)
            if cfg.resolution:
                self._publish_resolution(stored, lab)
        return labels

    def _observe(self, affordances: dict[str, int], oracle: str, crop_id: int) -> None:
        with self._vocab_lock:  # labeller workers propose at once; the vocabulary's memory is one
            self._observe_locked(affordances, oracle, crop_id)

    def _observe_locked(self, affordances: dict[str, int], oracle: str, crop_id: int) -> None:
        self.vocab.observe(affordances, oracle, crop_id)
        self._batch_seen += 1
        if self._batch_seen >= self.cfg.batch_size:
            self._batch_seen = 0
            self.vocab.end_batch()  # the batch's proposals become the base memory for the next one
        for name, rec in self.vocab.provenance().items():
            status = {"base": "accepted" if name not in BASE_AFFORDANCES else "base", "pending": "proposed",
                      "alias": "rejected"}.get(rec["status"], "proposed")
            if name in BASE_AFFORDANCES:
                status = "base"
            self.store.vocab_upsert(name, self.vocab.antonym(name)[0], status, {"memory": rec})

    def _publish_resolution(self, stored: Any, lab: Label) -> None:
        msg = {"schema": schema.RESOLUTION, "robot": stored.robot, "camera": stored.camera, "seq": int(stored.seq),
               "object_id": stored.object_id, "affordance": lab.affordance, "label": bool(lab.value),
               "confidence": lab.confidence, "source": lab.oracle, "stamp_ns": time.time_ns(),
               "crop_id": int(stored.id), "evidence": lab.evidence[:4000], "peer": self.cfg.peer,
               "box": [int(v) for v in stored.box], "task": stored.task}
        try:
            schema.validate(schema.RESOLUTION, msg)
            key = contract.resolution_key(stored.robot, stored.camera)
            pub = self._res_pubs.get(key)
            if pub is None:
                pub = self._res_pubs[key] = self.session.declare_publisher(key)
            pub.put(json.dumps(msg).encode())
            self.count("resolutions")
        except Exception as e:  # noqa: BLE001 - the answer is stored; only the fallback message is lost
            self.count("resolution_failed")
            log.warning("could not publish a resolution: %s", e)

    # ------------------------------------------------------------ learning

    def _learn_loop(self) -> None:
        """Learn, sign and push while holding the lineage's lock; otherwise follow the peer that holds it.

        On an SQLite store the lock is always held. On a store peers share, the lock is tried
        every ``learn_interval_s``: the holder's death ends its database session and the lock with
        it, so another peer takes over within an interval, starting from the newest accepted
        bundle in the store.
        """
        try:
            while not self._stop.wait(self.cfg.learn_interval_s):
                try:
                    leader = self._leader.try_acquire()
                    self.follow_store()
                    if leader:
                        self.learn_once()
                except Exception:  # noqa: BLE001 - a failed attempt is retried with more labels
                    self.count("learn_failed")
                    log.exception("learning attempt failed")
        finally:
            self._leader.release()

    def leads(self) -> bool:
        """Whether this peer holds its lineage's signing lock, taking it if it is free: only the holder
        signs, so a person's push or rollback on a shared store goes through it too."""
        return bool(self._leader.try_acquire())

    def follow_store(self) -> Bundle | None:
        """Serve the store's newest accepted bundle of the lineage if another peer sharing it signed a newer one.

        Every peer sharing a store signs with the same key, so the bundle verifies against this
        peer's own key (or a trusted one). Returns the bundle taken over, else None.
        """
        newest = self.store.latest_accepted_version(self.lineage)
        if newest is None or newest <= self.current.version:
            return None
        stored = self.store.latest_accepted(self.lineage)
        if stored is None or not stored.packed:
            return None
        b = bundle_mod.verify(stored.packed, self.trusted.with_key(self.key.public, "this peer"))
        with self._bundle_lock:
            self.current = b
        self._pushed[b.bundle_id] = b.version
        self.count("bundles_followed")
        log.info("following the store: %s (signed by another peer sharing it)", b.summary())
        return b

    def examples(self, names: list[str], audit: bool | None = False) -> dict[str, LabelledSet]:
        """Each name's labelled crops from the store (``audit``: only audited crops, or none of them)."""
        out = {}
        for n in names:
            _, z, y, oids = self.store.labelled_examples(n, encoder=self.encoder, audit=audit)
            if len(y):
                out[n] = LabelledSet(z, y, oids)
        return out

    def _looks_spent(self, name: str) -> int:
        """Looks at ``name`` since it was last accepted, from the store (a restart must not reset them)."""
        looks = 0
        for b in sorted(self.store.bundles(lineage=self.lineage), key=lambda b: (b.created_ns, b.version)):
            gate = (b.figures or {}).get("gate") or {}
            if name not in ([gate.get("changed")] + list(gate.get("changed_all") or [])):
                continue
            looks = 0 if b.status == "accepted" else looks + int(gate.get("look", 0) > 0)
        return looks

    def learn_once(self) -> list[Candidate]:
        """One learning pass: each affordance whose evidence grew enough gets a look; what passes goes out together.

        New affordances are looked at once they have ``learn.min_labels`` labels, again only
        after a few more; existing axes at most once per ``refit_window_s`` and only on
        ``refit_every`` fresh labels. After a look that spent part of the gate's error budget,
        the next waits until the labelled objects grew by ``gate.evidence_growth``. Every
        candidate accepted in one pass is signed into ONE bundle.
        """
        lc = self.cfg.learn
        names = list(dict.fromkeys([*self.current.names, *self.learning_targets(), *self._wanted]))
        examples = self.examples(names)
        audit = self.examples(names, audit=True)
        now = time.monotonic()
        refits_open = bool(self.cfg.refit_every) and now - self._last_refit >= self.cfg.refit_window_s
        tried_refit = False
        out: list[Candidate] = []
        accepted: list[Candidate] = []
        # new affordances first: they are what the robots are waiting for
        for name in sorted(set(examples) | set(audit), key=lambda n: n in self.current.names):
            sets = [s for s in (examples.get(name), audit.get(name)) if s is not None]
            n_labels = sum(s.n for s in sets)
            n_objects = len({o for s in sets for o in s.object_ids})
            st = self._attempts.get(name)
            if st is None:
                st = self._attempts[name] = {"labels": None, "objects": 0, "looks": self._looks_spent(name),
                                             "verdict": None, "evidence": ""}
            if name not in self.current.names:
                step = max(4, lc.min_labels // 4)  # a candidate is looked at again on a few more labels
                if n_labels < lc.min_labels or (st["labels"] is not None and n_labels < st["labels"] + step):
                    continue
            else:
                if not refits_open or n_labels < max(2 * lc.min_labels, (st["labels"] or 0) + self.cfg.refit_every):
                    continue  # an existing axis is refitted only on plenty of fresh labels, once a window
                tried_refit = True
            st["labels"] = n_labels
            if st["looks"] and n_objects < st["objects"] * (1 + lc.gate.evidence_growth):
                continue  # the evidence has not grown enough since the last look spent
            cand = self._candidate(name, examples, audit, look=st["looks"] + 1)
            st["verdict"], st["evidence"] = cand.verdict, cand.evidence
            if cand.verdict == INSUFFICIENT:
                self._ask_for_evidence(name)
            else:
                st["looks"] += 1
                st["objects"] = n_objects
                self._wanted.pop(name, None)
            out.append(cand)
            if cand.accepted:
                accepted.append(cand)
                if lc.learner == "text":
                    break  # a text update moves every axis: one per bundle
        if tried_refit:
            self._last_refit = now
        if accepted:
            self._publish_accepted(accepted)
        return out

    def _candidate(self, name: str, examples: dict[str, LabelledSet], audit: dict[str, LabelledSet],
                   look: int) -> Candidate:
        cur = self.current
        prompt = self.vocab.prompt(name) if name not in cur.names else None
        backbone = self.backbone() if self.cfg.learn.learner == "text" else None
        zero_shot = None
        if self._reference is not None and name in self._reference.names:
            zero_shot = self._reference.axes.select([name])
        elif self.cfg.model.arch:
            try:
                zero_shot = self.backbone().axes([prompt or AffordancePrompt.default(name)])
            except Exception:  # noqa: BLE001 - the zero-shot figure is informative only
                log.debug("no zero-shot axis for %s", name, exc_info=True)
        cand = learn_affordance(name, examples, config=self.cfg.learn, previous_axes=cur.axes,
                                previous_tables=cur.tables, previous_prompts=cur.prompts, prompt=prompt,
                                backbone=backbone, zero_shot_axes=zero_shot, tau=self.tau, look=look, audit=audit)
        figures = _jsonable({**cand.figures, "verdict": cand.verdict, "accepted": cand.accepted,
                             "reasons": cand.reasons})
        entry = {"affordance": name, "version": cur.version + 1, "verdict": cand.verdict, "accepted": cand.accepted,
                 "reasons": cand.reasons, "learner": cand.learner, "labels": cand.figures.get("labels"),
                 "evidence": cand.evidence, "gate": _jsonable(cand.figures.get("gate"))}
        self._recent.append(entry)
        log.info("gate: %s", cand.evidence)
        if cand.accepted:  # the first acceptance is when the name was learned; later ones are refits
            self._accepted.setdefault(name, {"first": entry})["last"] = entry
        elif cand.verdict != INSUFFICIENT:  # a look was spent: keep the refused candidate with its figures
            self.store.add_bundle(uuid.uuid4().hex[:16], self.lineage, cur.version + 1,
                                  list(cand.axes.names) if cand.axes is not None else [*cur.names, name],
                                  parent_version=cur.version, status="rejected", learner=cand.learner,
                                  figures=figures)
            self.count("candidates_rejected")
        else:
            self.count("insufficient_evidence")
        return cand

    def _publish_accepted(self, accepted: list[Candidate]) -> Bundle:
        """Every candidate accepted in one pass, signed as ONE bundle v+1 and pushed."""
        cur = self.current
        if len(accepted) == 1:
            cand = accepted[0]
            axes, tables, prompts = cand.axes, cand.tables, cand.prompts
            extra = {"discovery": cand.figures}
        else:  # prototype candidates change only their own row: compose them on the running bundle
            axes, prompts = cur.axes, list(cur.prompts)
            rows = {}
            for c in accepted:
                assert c.axes is not None and c.tables is not None
                axes = replace_axis(axes, c.axes.select([c.name]))
                rows[c.name] = table_row(c.tables, c.axes.names.index(c.name))
                have = {q.name for q in prompts}
                prompts += [p for p in c.prompts if p.name == c.name and p.name not in have]
            tables = replace_tables(axes.names, cur.tables, cur.names, rows)
            first = accepted[0].figures.get("gate") or {}
            per: dict[str, Any] = {}
            for c in accepted:
                per.update((c.figures.get("gate") or {}).get("per_affordance") or {})
            extra = {"discovery": {"gate": {**first, "changed_all": [c.name for c in accepted], "per_affordance": per},
                                   "candidates": [c.figures for c in accepted]}}
        assert axes is not None and tables is not None
        calibration = {"method": "isotonic", "input": "lambda",
                       "per_affordance": {c.name: c.calibration for c in accepted}}
        version = cur.version + 1
        # the next version is the store's, checked while holding the lineage's lock: versions never fork
        if not self._leader.try_acquire() or (self.store.latest_accepted_version(self.lineage) or 0) >= version:
            self.count("publish_not_leader")
            log.warning("not signing v%d of %s: another peer holds the lineage or signed it", version, self.lineage)
            self.follow_store()
            return cur
        b = bundle_mod.build(axes=axes, tables=tables, prompts=prompts, calibration=_jsonable(calibration),
                             extra=_jsonable(extra), encoder_fingerprint=cur.fingerprint, version=version,
                             key=self.key, lineage=self.lineage, parent_version=cur.version, tau_default=self.tau)
        figures = _jsonable({**extra["discovery"], "verdict": "accepted", "accepted": True,
                             "evidence": [c.evidence for c in accepted]})
        self.store.add_bundle(b.bundle_id, self.lineage, b.version, b.names, parent_version=cur.version,
                              status="accepted", learner=accepted[0].learner, figures=figures, packed=b.pack())
        model = next((c.model for c in accepted if c.model is not None), None)
        if model is not None and self._backbone is not None:
            import dataclasses

            self._backbone = dataclasses.replace(self._backbone, model=model)  # the text tower moved on
        with self._bundle_lock:
            self.current = b
        for c in accepted:
            st = self._attempts.get(c.name)
            if st is not None:
                st["looks"], st["objects"] = 0, 0  # a new family of looks: refits are paired against this one
        self.count("candidates_accepted", len(accepted))
        log.info("accepted %s for %s; pushing", b.summary(), ", ".join(c.name for c in accepted))
        self.push(b)
        return b

    def _ask_for_evidence(self, name: str) -> None:
        """The gate could not decide on the labels at hand: get more labels of ``name``.

        Stored crops with no label for it are queued for the oracles (most informative first),
        and with ``labeling.request_frames`` the robots that sent crops lately are asked to
        forward every crop of their next frames (``a4d.discovery_request/v1``), at most once per
        ``labeling.request_interval_s`` per affordance.
        """
        cfg = self.cfg.labeling
        now = time.monotonic()
        last = self._wanted.get(name)
        if last is not None and now - last < cfg.request_interval_s:
            return  # asked lately; the labeller keeps adding the name to every crop meanwhile
        self._wanted[name] = now
        room = max(0, self._label_q.maxsize - self._label_q.qsize())
        queued = 0
        for crop in self.store.crops_to_label(name, limit=min(room, cfg.evidence_batch)):
            self._enqueue_label(crop.id)
            queued += 1
        self.count("evidence_crops_queued", queued)
        if cfg.request_frames and self.session is not None:
            for robot, camera in self.store.recent_sources(limit=cfg.request_sources):
                msg = {"schema": schema.DISCOVERY_REQUEST, "frames": cfg.request_frames, "affordance": name,
                       "requester": f"peer:{self.cfg.peer}", "stamp_ns": time.time_ns()}
                try:
                    self.session.put(contract.discovery_request_key(robot, camera),
                                     json.dumps(schema.validate(schema.DISCOVERY_REQUEST, msg)).encode())
                    self.count("discovery_requests_sent")
                except Exception as e:  # noqa: BLE001 - the stored crops are still being labelled
                    log.warning("could not ask %s/%s for frames: %s", robot, camera, e)
        log.info("evidence for %s is short: %d stored crop(s) queued for labels%s", name, queued,
                 f", robots asked for {cfg.request_frames} frame(s)" if cfg.request_frames else "")

    def push(self, b: Bundle) -> None:
        try:
            self._bundle_pub.put(b.pack())
            self.count("bundles_pushed")
        except Exception as e:  # noqa: BLE001 - the queryable still serves it to robots that ask
            self.count("push_failed")
            log.warning("could not publish bundle v%d: %s", b.version, e)

    # ------------------------------------------------------------ status

    def _status_loop(self) -> None:
        while not self._stop.wait(self.cfg.status_interval_s):
            try:
                self._refresh_status()
                with self._counter_lock:
                    counters = dict(self.counters)
                self._summary.maybe_log(counters)
            except Exception:  # noqa: BLE001
                self.count("status_failed")
                log.debug("status refresh failed", exc_info=True)

    def _refresh_status(self) -> None:
        msg = self.status()
        with self._status_lock:
            self._status = msg

    def status(self) -> dict:
        counts = self.store.counts()
        with self._counter_lock:
            intake = dict(self.counters)
        lc = self.cfg.learn
        label_counts = self.store.label_counts()
        targets = {n: {"labels": sum(label_counts.get(n, {}).values()), "needed": lc.min_labels,
                       "positive": label_counts.get(n, {}).get(1, 0)} for n in self.learning_targets()}
        oracle_stats = {}
        for o in getattr(self._oracle, "oracles", [self._oracle]):
            if o is not None and hasattr(o, "stats"):
                oracle_stats[o.name] = o.stats()
        msg = {
            "schema": schema.PEER_STATUS, "peer": self.cfg.peer,
            "uptime_s": round(time.monotonic() - self.started, 3),
            "store": {k: counts[k] for k in ("crops", "labelled_crops", "labels", "proposals", "evicted_crops",
                                             "crops_by_robot", "labels_by_affordance", "labels_by_oracle")
                      if k in counts},
            "vocabulary": {"memory": self.vocab.known_names(), "pending": self.vocab.pending_names(),
                           "by_status": counts.get("vocabulary", {}), "in_bundle": list(self.current.names)},
            "bundles": {"lineage": self.lineage, "current": {"id": self.current.bundle_id,
                                                             "version": self.current.version,
                                                             "names": list(self.current.names)},
                        "by_status": counts.get("bundles", {}), "recent": list(self._recent),
                        "accepted": dict(self._accepted),
                        # holds the lineage's lock: learns, signs and pushes (always, on an SQLite store)
                        "leader": bool(self._leader.held)},
            "fleet": counts.get("fleet", {}),
            "intake": intake,
            "oracles": oracle_stats,
            "learning": {"learner": lc.learner, "targets": targets,
                         "gate": {n: {k: st.get(k) for k in ("looks", "verdict", "evidence")}
                                  for n, st in self._attempts.items()},
                         "wanted": sorted(self._wanted), "drift": self.drift()},
        }
        return schema.validate(schema.PEER_STATUS, json.loads(json.dumps(msg, default=str)))


    def drift(self, alpha: float = 0.05) -> dict:
        """Per axis of the running bundle: the robots' own decisions (η > ½) on audited crops vs the oracles.

        Audited crops are a random sample of crops the robots were sure about, so this is an
        unbiased check of what is deployed; a ``warning`` is raised when the upper bound of
        its balanced accuracy falls below the figure the bundle was accepted with.
        """
        out: dict[str, dict] = {}
        gate = ((self.current.manifest.get("discovery") or {}).get("gate") or {}).get("per_affordance") or {}
        for name in self.current.names:
            rows = [r for r in self.store.audited(name) if r[3] == self.current.version] or self.store.audited(name)
            if not rows:
                continue
            y = np.array([r[1] for r in rows])
            correct = (np.array([r[0] for r in rows], np.float32) > np.float32(0.5)) == y.astype(bool)
            oids = [r[2] for r in rows]
            ba = balanced_with_bound(correct, y, oids, alpha)
            entry = {"crops": len(rows), "pos_objects": ba["pos_objects"], "neg_objects": ba["neg_objects"],
                     "balanced_accuracy": ba["balanced_accuracy"], "lower": ba["lower"], "alpha": alpha}
            if ba["balanced_accuracy"] is not None:
                upper = 1.0 - balanced_lower_bound(1 - ba["pos_recall"], ba["pos_objects"], 1 - ba["neg_recall"],
                                                   ba["neg_objects"], z_value(alpha))
                entry["upper"] = upper
                claimed = ((gate.get(name) or {}).get("after") or {}).get("balanced_accuracy")
                if claimed is not None:
                    entry["claimed"] = claimed
                    entry["warning"] = bool(upper < claimed)
                    key = (name, self.current.version)
                    if entry["warning"] and key not in self._drift_warned:
                        self._drift_warned.add(key)
                        log.warning("drift: %s on %d audited crops is at %.3f balanced (upper bound %.3f), below the "
                                    "%.3f bundle v%d was accepted with", name, len(rows), ba["balanced_accuracy"],
                                    upper, claimed, self.current.version)
            out[name] = entry
        return out


class _Summary:
    """One INFO line every ``interval_s`` (0 = never): crops, labels and verdicts since the last one."""

    def __init__(self, logger: logging.Logger, interval_s: float) -> None:
        self.logger, self.interval_s = logger, interval_s
        self._last: dict[str, int] = {}
        self._at = time.monotonic()

    def maybe_log(self, counters: dict[str, int], now: float | None = None) -> str | None:
        now = time.monotonic() if now is None else now
        if self.interval_s <= 0 or now - self._at < self.interval_s:
            return None
        d = {k: v - self._last.get(k, 0) for k, v in counters.items()}
        self._last, since, self._at = dict(counters), now - self._at, now
        refused = {k.removeprefix("rejected_"): v for k, v in sorted(d.items()) if k.startswith("rejected_") and v}
        line = (f"last {since:.0f} s: {d.get('stored', 0)} crops stored ({d.get('duplicate', 0)} duplicates, "
                f"{sum(refused.values())} refused{' ' + str(refused) if refused else ''}), "
                f"{d.get('labels', 0)} labels, verdicts: {d.get('candidates_accepted', 0)} accepted, "
                f"{d.get('candidates_rejected', 0)} rejected, {d.get('insufficient_evidence', 0)} insufficient "
                f"evidence; {d.get('bundles_pushed', 0)} bundles pushed")
        self.logger.info("%s", line)
        return line


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


def run_peer(cfg: DiscoveryConfig, stop: threading.Event | None = None) -> int:
    import signal

    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        peer = DiscoveryPeer(cfg)
    except (OSError, ValueError) as e:
        if isinstance(e, UserInputError):
            raise
        raise UserInputError(str(e)) from e
    console = None
    try:
        if cfg.console.enabled:  # checked and bound before the peer starts; served once it runs
            from .console import make_console

            console = make_console(peer, cfg.console)
        peer.start()
        if console is not None:
            console.start()
        stop.wait()
    finally:
        if console is not None:
            console.stop()
        peer.close()
    return 0
