-- no-transaction
-- Issue 10. Never edit once shipped.
--
-- 1. `external_code` is unique per clinic, not across clinics: a clinic
--    creating another clinic's code must get the answer a free code gets,
--    or it learns (and can pre-claim) the other clinic's codes. SQLite
--    cannot drop the table constraint of 0001, so `recipients` is rebuilt
--    (https://sqlite.org/lang_altertable.html#otheralter, the 12 steps),
--    keeping every row, its `seq` (pagination walks it) and every column.
-- 2. `server_keys`: secrets the server makes on its first start and keeps,
--    such as the key that seals page tokens (api/page_tokens.rs).
--
-- Why without sqlx's transaction: foreign keys must be off while the table
-- is rebuilt (with them on, DROP TABLE would cascade-delete every session,
-- calibration and job), and SQLite ignores that pragma inside a
-- transaction. The rebuild is its own transaction below, so it happens
-- whole or not at all; if the process dies after COMMIT but before sqlx
-- records the migration, running it again rebuilds the same table again
-- (every statement is safe to repeat). The store runs migrations on a
-- connection of their own and closes it, so the pragma never reaches a
-- serving connection.
PRAGMA foreign_keys = OFF;
BEGIN IMMEDIATE;

CREATE TABLE recipients_0004 (
    seq            INTEGER PRIMARY KEY,
    id             TEXT    NOT NULL,
    external_code  TEXT    NOT NULL,
    display_name   TEXT    NOT NULL,
    notes          TEXT    NOT NULL DEFAULT '',
    created_at     INTEGER NOT NULL,
    updated_at     INTEGER NOT NULL,
    active_version INTEGER,
    -- NULL: only admins can reach the recipient (see 0002).
    clinic_id      TEXT REFERENCES clinics (id),
    CONSTRAINT recipients_id_key UNIQUE (id),
    CONSTRAINT recipients_active_version_fkey FOREIGN KEY (id, active_version)
        REFERENCES calibrations (recipient_id, version)
);
INSERT INTO recipients_0004
    (seq, id, external_code, display_name, notes, created_at, updated_at, active_version,
     clinic_id)
SELECT seq, id, external_code, display_name, notes, created_at, updated_at, active_version,
       clinic_id
FROM recipients;
DROP TABLE recipients;
ALTER TABLE recipients_0004 RENAME TO recipients;
CREATE INDEX recipients_clinic_seq_idx ON recipients (clinic_id, seq);
-- One code per clinic; recipients without a clinic share one namespace
-- (a plain UNIQUE would let any number of NULL clinics repeat a code).
CREATE UNIQUE INDEX recipients_clinic_code_key
    ON recipients (COALESCE(clinic_id, ''), external_code);

CREATE TABLE IF NOT EXISTS server_keys (
    name       TEXT    NOT NULL PRIMARY KEY,
    secret     BLOB    NOT NULL CHECK (length(secret) = 32),
    created_at INTEGER NOT NULL
);

COMMIT;
PRAGMA foreign_keys = ON;
