"""The store's schema: ordered migrations, written once in SQLite's dialect.

``MIGRATIONS[i]`` takes a store from schema version ``i`` to ``i + 1``; both backends apply
the same list (``backends.py`` rewrites each statement for PostgreSQL in one function,
:func:`~a4d_edge.discovery.store.backends.postgres_statement`). Never edit a released entry;
append a new one.
"""

from __future__ import annotations

APPLICATION_ID = 0x41344445  # "A4DE": marks the file as a discovery store
_HOUR_NS = 3_600_000_000_000

MIGRATIONS: list[list[str]] = [
    # 1: the event tables.
    [
        f"PRAGMA application_id = {APPLICATION_ID}",
        # AUTOINCREMENT: an evicted crop's id is never reused, so "crop<id>" stays unambiguous.
        """CREATE TABLE crops (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            sha256 TEXT NOT NULL UNIQUE,
            jpeg BLOB NOT NULL,
            embedding BLOB NOT NULL,          -- little-endian float32
            dim INTEGER NOT NULL CHECK (dim > 0),
            robot TEXT NOT NULL,
            camera TEXT NOT NULL,
            seq INTEGER NOT NULL,
            stamp_ns INTEGER NOT NULL,
            received_ns INTEGER NOT NULL,
            object_id,                        -- no type: keeps an int an int and a str a str
            detector_label TEXT,
            box TEXT NOT NULL,                -- JSON [x0, y0, x1, y1]
            task TEXT,
            bundle_id TEXT,
            bundle_version INTEGER,
            bundle_kind TEXT,
            encoder TEXT
        )""",
        "CREATE INDEX crops_robot ON crops(robot, id)",
        # The robot's per-affordance view, one row per name: ranking by |prob - 0.5| in SQL.
        """CREATE TABLE crop_scores (
            crop_id INTEGER NOT NULL REFERENCES crops(id) ON DELETE CASCADE,
            idx INTEGER NOT NULL,
            name TEXT NOT NULL,
            prob REAL NOT NULL,
            uncertain INTEGER NOT NULL,
            PRIMARY KEY (crop_id, idx)
        )""",
        "CREATE INDEX crop_scores_name ON crop_scores(name, crop_id)",
        """CREATE TABLE proposals (
            id INTEGER PRIMARY KEY,
            crop_id INTEGER NOT NULL REFERENCES crops(id) ON DELETE CASCADE,
            oracle TEXT NOT NULL,
            affordances TEXT NOT NULL,        -- JSON {name: 0 | 1}
            raw TEXT,
            template TEXT,
            latency_s REAL NOT NULL DEFAULT 0,
            tokens_in INTEGER NOT NULL DEFAULT 0,
            tokens_out INTEGER NOT NULL DEFAULT 0,
            cost REAL NOT NULL DEFAULT 0,
            attempts INTEGER NOT NULL DEFAULT 1,
            created_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX proposals_crop ON proposals(crop_id, oracle)",
        """CREATE TABLE labels (
            id INTEGER PRIMARY KEY,
            crop_id INTEGER NOT NULL REFERENCES crops(id) ON DELETE CASCADE,
            affordance TEXT NOT NULL,
            value INTEGER NOT NULL CHECK (value IN (0, 1)),
            raw_value INTEGER,
            confidence TEXT NOT NULL,
            oracle TEXT NOT NULL,
            evidence TEXT NOT NULL DEFAULT '',
            details TEXT NOT NULL DEFAULT '{}',
            raw TEXT,
            template TEXT,
            latency_s REAL NOT NULL DEFAULT 0,
            tokens_in INTEGER NOT NULL DEFAULT 0,
            tokens_out INTEGER NOT NULL DEFAULT 0,
            cost REAL NOT NULL DEFAULT 0,
            attempts INTEGER NOT NULL DEFAULT 1,
            who TEXT,
            created_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX labels_crop ON labels(crop_id, affordance, id)",
        "CREATE INDEX labels_affordance ON labels(affordance, crop_id)",
        """CREATE TABLE vocabulary (
            name TEXT PRIMARY KEY,
            antonym TEXT,
            status TEXT NOT NULL CHECK (status IN ('proposed', 'accepted', 'rejected', 'base')),
            provenance TEXT NOT NULL DEFAULT '{}',
            created_ns INTEGER NOT NULL,
            updated_ns INTEGER NOT NULL
        )""",
        """CREATE TABLE bundles (
            bundle_id TEXT PRIMARY KEY,
            lineage TEXT NOT NULL,
            version INTEGER NOT NULL,
            parent_version INTEGER,
            status TEXT NOT NULL CHECK (status IN ('candidate', 'accepted', 'rejected')),
            learner TEXT,
            affordances TEXT NOT NULL,        -- JSON list
            figures TEXT NOT NULL DEFAULT '{}',
            packed BLOB,
            created_ns INTEGER NOT NULL,
            updated_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX bundles_lineage ON bundles(lineage, status, version)",
        """CREATE TABLE acks (
            id INTEGER PRIMARY KEY,
            robot TEXT NOT NULL,
            bundle_id TEXT,
            version INTEGER,
            kind TEXT,
            accepted INTEGER NOT NULL,
            reason TEXT,
            detail TEXT NOT NULL DEFAULT '',
            active_id TEXT,
            active_version INTEGER,
            active_kind TEXT,
            stamp_ns INTEGER NOT NULL,
            received_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX acks_robot ON acks(robot, id)",
    ],
    # 2: oracle spending per hour (for budgets) and persistent counters; usage already in
    # labels and proposals is carried over so a budget sees it.
    [
        """CREATE TABLE oracle_usage (
            oracle TEXT NOT NULL,
            hour INTEGER NOT NULL,            -- unix time // 3600
            calls INTEGER NOT NULL DEFAULT 0,
            tokens_in INTEGER NOT NULL DEFAULT 0,
            tokens_out INTEGER NOT NULL DEFAULT 0,
            cost REAL NOT NULL DEFAULT 0,
            PRIMARY KEY (oracle, hour)
        )""",
        f"""INSERT INTO oracle_usage (oracle, hour, calls, tokens_in, tokens_out, cost)
            SELECT oracle, hour, sum(calls), sum(tokens_in), sum(tokens_out), sum(cost) FROM (
                SELECT oracle, created_ns / {_HOUR_NS} AS hour, attempts AS calls, tokens_in, tokens_out, cost
                FROM labels
                UNION ALL
                SELECT oracle, created_ns / {_HOUR_NS}, attempts, tokens_in, tokens_out, cost FROM proposals
            ) GROUP BY oracle, hour""",
        "CREATE TABLE counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL)",
    ],
    # 3: why the robot forwarded the crop ("uncertain", "requested", "audit"). Audited crops
    # are a random sample of confident ones: the unbiased evidence for refits and drift.
    [
        "ALTER TABLE crops ADD COLUMN reason TEXT",
        "CREATE INDEX crops_reason ON crops(reason, id)",
    ],
    # 4: leases on crops being labelled, so that peers sharing one database label each crop once.
    [
        """CREATE TABLE label_claims (
            crop_id INTEGER PRIMARY KEY REFERENCES crops(id) ON DELETE CASCADE,
            owner TEXT NOT NULL,              -- the peer's name
            until_ns INTEGER NOT NULL         -- the lease ends here (unix ns)
        )""",
    ],
]
SCHEMA_VERSION = len(MIGRATIONS)
