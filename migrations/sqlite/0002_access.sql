-- Access control (issue 5): clinics own recipients; bearer tokens with roles;
-- an audit trail of security-relevant actions. Never edit once shipped.

CREATE TABLE clinics (
    seq          INTEGER PRIMARY KEY,
    id           TEXT    NOT NULL,
    display_name TEXT    NOT NULL,
    created_at   INTEGER NOT NULL,
    CONSTRAINT clinics_id_key UNIQUE (id),
    CONSTRAINT clinics_display_name_key UNIQUE (display_name)
);

-- NULL: created before clinics existed, or by an admin without a clinic;
-- only admins can reach such a recipient.
ALTER TABLE recipients ADD COLUMN clinic_id TEXT REFERENCES clinics (id);
CREATE INDEX recipients_clinic_seq_idx ON recipients (clinic_id, seq);

-- A token is stored only as the SHA-256 of its secret (the secret is 256
-- random bits, so a fast hash is enough: nothing to brute-force).
CREATE TABLE tokens (
    seq           INTEGER PRIMARY KEY,
    id            TEXT    NOT NULL,
    secret_sha256 BLOB    NOT NULL,
    role          TEXT    NOT NULL CHECK (role IN ('admin', 'clinician', 'device')),
    clinic_id     TEXT    REFERENCES clinics (id) ON DELETE CASCADE,
    recipient_id  TEXT    REFERENCES recipients (id) ON DELETE CASCADE,
    label         TEXT    NOT NULL DEFAULT '',
    created_at    INTEGER NOT NULL,
    created_by    TEXT    NOT NULL,
    expires_at    INTEGER,
    revoked_at    INTEGER,
    CONSTRAINT tokens_id_key UNIQUE (id),
    CONSTRAINT tokens_secret_key UNIQUE (secret_sha256),
    CONSTRAINT tokens_scope_check CHECK (
        (role = 'admin' AND clinic_id IS NULL AND recipient_id IS NULL)
        OR (role = 'clinician' AND clinic_id IS NOT NULL AND recipient_id IS NULL)
        OR (role = 'device' AND clinic_id IS NULL AND recipient_id IS NOT NULL)
    )
);

-- Who did what, when. Rows are only ever inserted.
CREATE TABLE audit_events (
    seq    INTEGER PRIMARY KEY,
    at     INTEGER NOT NULL,
    actor  TEXT    NOT NULL,
    action TEXT    NOT NULL,
    target TEXT    NOT NULL,
    detail TEXT    NOT NULL DEFAULT ''
);
