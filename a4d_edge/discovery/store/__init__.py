"""The discovery peer's crash-safe store: crops, proposals, labels, vocabulary, bundles, acks.

Everything the peer learns from costs something (a robot's bandwidth, an oracle's money,
a person's time), so every event is committed before it is acknowledged: ``add_crop``,
``add_label`` … return only after ``COMMIT``, one transaction per event (a group of crops
in one, :meth:`~DiscoveryStore.add_crops`).

Two backends behind one class (``backends.py``): an **SQLite file**, the embedded default, in
WAL mode with ``synchronous=FULL`` so a committed row survives ``kill -9`` or a power loss; and
**PostgreSQL** (``store = "postgresql://…"``), a database several peers share: intake from all
of them stores each crop once (by its JPEG's sha256), each crop is labelled by the one peer
holding its lease (:meth:`~DiscoveryStore.claim_crop`), and one peer at a time learns, signs
and pushes a lineage (:meth:`~DiscoveryStore.leader_lock`); a restart of the database costs a
call a wait, not the store (the connection is re-opened and a transaction cut short runs again
as a whole, ``backends.PgConnection``). Both have the same schema versions
and apply the same :data:`MIGRATIONS` in order at open, each in its own transaction; a store
written by a newer version of the code is refused (:class:`~a4d_edge.errors.UserInputError`)
rather than guessed at.

Concurrency: one connection per store object guarded by a re-entrant lock, so any thread may
call any method. Other processes (other peers, an ``a4d-edge label`` session) are serialised
by the database: SQLite's writers take the file's lock up front (``BEGIN IMMEDIATE``) and wait
up to ``busy_timeout_s``.

The table groups live in their own modules (``crops``, ``labels``, ``vocab``, ``bundles``,
``fleet``), the dataset export in ``export``; :class:`DiscoveryStore` joins them. See
``docs/discovery.md``.
"""

from __future__ import annotations

from .backends import is_database_url
from .base import counter, replayed
from .bundles import BundlesMixin
from .crops import CropsMixin
from .export import ExportMixin
from .fleet import FleetMixin
from .labels import LabelsMixin
from .migrations import APPLICATION_ID, MIGRATIONS, SCHEMA_VERSION
from .rows import (
    AUDIT,
    BUNDLE_STATUSES,
    VOCAB_STATUSES,
    StoredBundle,
    StoredCrop,
    StoredLabel,
    StoredProposal,
    UnknownCrop,
    VocabEntry,
)
from .vocab import VocabMixin

__all__ = [
    "APPLICATION_ID", "AUDIT", "BUNDLE_STATUSES", "MIGRATIONS", "SCHEMA_VERSION", "VOCAB_STATUSES",
    "DiscoveryStore", "StoredBundle", "StoredCrop", "StoredLabel", "StoredProposal", "UnknownCrop", "VocabEntry",
    "is_database_url",
]


class DiscoveryStore(CropsMixin, LabelsMixin, VocabMixin, BundlesMixin, FleetMixin, ExportMixin):
    """The peer's store (an SQLite file or a PostgreSQL URL). Thread-safe; a context manager.

    ``max_crops`` bounds the crops kept: after each insert the oldest unlabelled crops go
    first, labelled ones only when no unlabelled crop is left (the crop just added is never
    the one evicted). ``keep_acks`` keeps the newest acks per robot (None: all).
    ``create=False`` refuses an SQLite path that does not exist yet.
    """

    @replayed
    def counts(self) -> dict:
        """A JSON-able summary for the peer's status queryable (string keys throughout)."""
        with self._read() as c:
            crops = int(c.execute("SELECT count(*) FROM crops").fetchone()[0])
            labelled = int(c.execute("SELECT count(DISTINCT crop_id) FROM labels").fetchone()[0])
            n_labels = int(c.execute("SELECT count(*) FROM labels").fetchone()[0])
            n_props = int(c.execute("SELECT count(*) FROM proposals").fetchone()[0])
            evicted = counter(c, "evicted_crops")
            by_status: dict[str, int] = {s: 0 for s in BUNDLE_STATUSES}
            for s, n in c.execute("SELECT status, count(*) FROM bundles GROUP BY status"):
                by_status[s] = int(n)
            robots = {r[0]: int(r[1]) for r in c.execute("SELECT robot, count(*) FROM crops GROUP BY robot")}
        vocab: dict[str, list[str]] = {s: [] for s in VOCAB_STATUSES}
        for e in self.vocab():
            vocab[e.status].append(e.name)
        return {
            "schema_version": SCHEMA_VERSION,
            "crops": crops,
            "crops_by_robot": robots,
            "labelled_crops": labelled,
            "evicted_crops": evicted,
            "labels": n_labels,
            "proposals": n_props,
            "labels_by_affordance": {a: {str(v): n for v, n in d.items()} for a, d in self.label_counts().items()},
            "labels_by_oracle": self.labels_by_oracle(),
            "oracle_usage": self.oracle_usage(),
            "vocabulary": vocab,
            "bundles": by_status,
            "fleet": self.fleet(),
        }
