-- trunkcal schema on PostgreSQL: the final state of migrations/sqlite/0001–0007
-- in one file. Never edit once shipped: add 0002_….sql (and its SQLite twin).
--
-- Conventions as on SQLite: times are BIGINT unix milliseconds; ids are 32-char
-- lowercase hex; `seq` is an identity column that keyset pagination walks (never
-- reused); flags are 0/1 BIGINT (the store's SQL is shared with SQLite, see
-- server/src/store/db.rs). Every integer the code reads is BIGINT, blobs are
-- BYTEA. Unique constraints are named as store::map_constraint expects.

CREATE TABLE clinics (
    seq          BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id           TEXT   NOT NULL,
    display_name TEXT   NOT NULL,
    created_at   BIGINT NOT NULL,
    CONSTRAINT clinics_id_key UNIQUE (id),
    CONSTRAINT clinics_display_name_key UNIQUE (display_name)
);

CREATE TABLE recipients (
    seq            BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id             TEXT   NOT NULL,
    external_code  TEXT   NOT NULL,
    display_name   TEXT   NOT NULL,
    notes          TEXT   NOT NULL DEFAULT '',
    created_at     BIGINT NOT NULL,
    updated_at     BIGINT NOT NULL,
    -- The served calibration (foreign key added below, after calibrations).
    active_version BIGINT,
    -- NULL: only admins can reach the recipient.
    clinic_id      TEXT REFERENCES clinics (id),
    -- Bumped with every write a Fuse opening depends on (SQLite's 0008).
    generation     BIGINT NOT NULL DEFAULT 0,
    CONSTRAINT recipients_id_key UNIQUE (id)
);
CREATE INDEX recipients_clinic_seq_idx ON recipients (clinic_id, seq);
CREATE UNIQUE INDEX recipients_clinic_code_key
    ON recipients (COALESCE(clinic_id, ''), external_code);

CREATE TABLE recipient_sensors (
    recipient_id TEXT   NOT NULL,
    position     BIGINT NOT NULL,
    name         TEXT   NOT NULL,
    site         TEXT   NOT NULL,
    CONSTRAINT recipient_sensors_pkey PRIMARY KEY (recipient_id, position),
    CONSTRAINT recipient_sensors_name_key UNIQUE (recipient_id, name),
    CONSTRAINT recipient_sensors_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);

CREATE TABLE sessions (
    seq              BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id               TEXT   NOT NULL,
    recipient_id     TEXT   NOT NULL,
    kind             TEXT   NOT NULL CHECK (kind IN ('mocap', 'goniometer', 'wear')),
    sample_rate_hz   DOUBLE PRECISION NOT NULL,
    sensors_json     TEXT   NOT NULL,
    recorded_at      BIGINT NOT NULL,
    notes            TEXT   NOT NULL DEFAULT '',
    created_at       BIGINT NOT NULL,
    frame_count      BIGINT NOT NULL CHECK (frame_count > 0),
    trial_count      BIGINT NOT NULL,
    duration_s       DOUBLE PRECISION NOT NULL,
    reference_frames BIGINT NOT NULL,
    state            TEXT   NOT NULL DEFAULT 'complete'
        CHECK (state IN ('recording', 'complete', 'interrupted')),
    CONSTRAINT sessions_id_key UNIQUE (id),
    CONSTRAINT sessions_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);
CREATE INDEX sessions_recipient_recorded_idx ON sessions (recipient_id, recorded_at);
CREATE INDEX sessions_recording_idx ON sessions (state) WHERE state = 'recording';

CREATE TABLE session_chunks (
    session_id  TEXT   NOT NULL,
    seq         BIGINT NOT NULL CHECK (seq >= 0),
    frame_count BIGINT NOT NULL CHECK (frame_count > 0),
    bytes       BYTEA  NOT NULL,
    crc32       BIGINT NOT NULL,
    CONSTRAINT session_chunks_pkey PRIMARY KEY (session_id, seq),
    CONSTRAINT session_chunks_session_fkey FOREIGN KEY (session_id)
        REFERENCES sessions (id) ON DELETE CASCADE
);

CREATE TABLE calibrations (
    recipient_id          TEXT   NOT NULL,
    version               BIGINT NOT NULL CHECK (version >= 1),
    job_id                TEXT   NOT NULL,
    spec_json             TEXT   NOT NULL,
    document_json         TEXT   NOT NULL,
    default_fusion        TEXT   NOT NULL,
    training_metrics_json TEXT   NOT NULL,
    test_metrics_json     TEXT,
    warnings_json         TEXT   NOT NULL,
    created_at            BIGINT NOT NULL,
    CONSTRAINT calibrations_pkey PRIMARY KEY (recipient_id, version),
    CONSTRAINT calibrations_job_id_key UNIQUE (job_id),
    CONSTRAINT calibrations_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);
ALTER TABLE recipients ADD CONSTRAINT recipients_active_version_fkey
    FOREIGN KEY (id, active_version) REFERENCES calibrations (recipient_id, version);

CREATE TABLE calibration_activations (
    seq          BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    recipient_id TEXT   NOT NULL,
    version      BIGINT NOT NULL,
    activated_at BIGINT NOT NULL,
    actor        TEXT   NOT NULL,
    CONSTRAINT calibration_activations_calibration_fkey FOREIGN KEY (recipient_id, version)
        REFERENCES calibrations (recipient_id, version) ON DELETE CASCADE
);
CREATE INDEX calibration_activations_calibration_idx
    ON calibration_activations (recipient_id, version);

CREATE TABLE jobs (
    seq                 BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id                  TEXT   NOT NULL,
    recipient_id        TEXT   NOT NULL,
    state               TEXT   NOT NULL
        CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    spec_json           TEXT   NOT NULL,
    progress            DOUBLE PRECISION NOT NULL DEFAULT 0
        CHECK (progress >= 0 AND progress <= 1),
    stage               TEXT   NOT NULL,
    error               TEXT,
    calibration_version BIGINT,
    attempts            BIGINT NOT NULL DEFAULT 0,
    lease_owner         TEXT,
    lease_expires_at    BIGINT,
    lease_ms            BIGINT,
    cancel_requested    BIGINT NOT NULL DEFAULT 0 CHECK (cancel_requested IN (0, 1)),
    created_at          BIGINT NOT NULL,
    started_at          BIGINT,
    finished_at         BIGINT,
    CONSTRAINT jobs_id_key UNIQUE (id),
    CONSTRAINT jobs_lease_check CHECK (
        (state = 'running') = (lease_owner IS NOT NULL AND lease_expires_at IS NOT NULL)
    ),
    CONSTRAINT jobs_succeeded_check CHECK (
        state <> 'succeeded' OR calibration_version IS NOT NULL
    ),
    CONSTRAINT jobs_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE,
    CONSTRAINT jobs_calibration_fkey FOREIGN KEY (recipient_id, calibration_version)
        REFERENCES calibrations (recipient_id, version)
);
CREATE INDEX jobs_state_seq_idx ON jobs (state, seq);
CREATE INDEX jobs_recipient_seq_idx ON jobs (recipient_id, seq);

CREATE TABLE tokens (
    seq           BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id            TEXT   NOT NULL,
    secret_sha256 BYTEA  NOT NULL,
    role          TEXT   NOT NULL CHECK (role IN ('admin', 'clinician', 'device')),
    clinic_id     TEXT   REFERENCES clinics (id) ON DELETE CASCADE,
    recipient_id  TEXT   REFERENCES recipients (id) ON DELETE CASCADE,
    label         TEXT   NOT NULL DEFAULT '',
    created_at    BIGINT NOT NULL,
    created_by    TEXT   NOT NULL,
    expires_at    BIGINT,
    revoked_at    BIGINT,
    CONSTRAINT tokens_id_key UNIQUE (id),
    CONSTRAINT tokens_secret_key UNIQUE (secret_sha256),
    CONSTRAINT tokens_scope_check CHECK (
        (role = 'admin' AND clinic_id IS NULL AND recipient_id IS NULL)
        OR (role = 'clinician' AND clinic_id IS NOT NULL AND recipient_id IS NULL)
        OR (role = 'device' AND clinic_id IS NULL AND recipient_id IS NOT NULL)
    )
);

CREATE TABLE audit_events (
    seq    BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    at     BIGINT NOT NULL,
    actor  TEXT   NOT NULL,
    action TEXT   NOT NULL,
    target TEXT   NOT NULL,
    detail TEXT   NOT NULL DEFAULT ''
);

CREATE TABLE wear_summaries (
    seq           BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id            TEXT   NOT NULL,
    recipient_id  TEXT   NOT NULL,
    source        TEXT   NOT NULL CHECK (source IN ('upload', 'fuse')),
    session_id    TEXT,
    sensors_json  TEXT   NOT NULL,
    started_at    BIGINT NOT NULL,
    ended_at      BIGINT NOT NULL,
    frame_count   BIGINT NOT NULL CHECK (frame_count >= 0),
    window_count  BIGINT NOT NULL CHECK (window_count >= 0),
    windows_json  TEXT   NOT NULL,
    created_at    BIGINT NOT NULL,
    CONSTRAINT wear_summaries_id_key UNIQUE (id),
    CONSTRAINT wear_summaries_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);
CREATE INDEX wear_summaries_recipient_time_idx ON wear_summaries (recipient_id, started_at);
CREATE UNIQUE INDEX wear_summaries_session_idx ON wear_summaries (session_id)
    WHERE session_id IS NOT NULL;

CREATE TABLE recalibration_requests (
    seq           BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id            TEXT   NOT NULL,
    recipient_id  TEXT   NOT NULL,
    reason        TEXT   NOT NULL,
    requested_by  TEXT   NOT NULL,
    created_at    BIGINT NOT NULL,
    session_id    TEXT,
    job_id        TEXT,
    resolved_at   BIGINT,
    resolved_by   TEXT,
    resolution    TEXT,
    CONSTRAINT recalibration_requests_id_key UNIQUE (id),
    CONSTRAINT recalibration_requests_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE,
    CONSTRAINT recalibration_requests_job_fkey FOREIGN KEY (job_id)
        REFERENCES jobs (id) ON DELETE SET NULL,
    CONSTRAINT recalibration_requests_resolved_check CHECK (
        (resolved_at IS NULL) = (resolved_by IS NULL)
    )
);
CREATE UNIQUE INDEX recalibration_requests_one_open_idx
    ON recalibration_requests (recipient_id) WHERE resolved_at IS NULL;
CREATE INDEX recalibration_requests_recipient_seq_idx
    ON recalibration_requests (recipient_id, seq);

CREATE TABLE server_keys (
    name       TEXT   NOT NULL PRIMARY KEY,
    secret     BYTEA  NOT NULL CHECK (length(secret) = 32),
    created_at BIGINT NOT NULL
);

CREATE TABLE request_ids (
    caller        TEXT   NOT NULL,
    request_id    TEXT   NOT NULL,
    rpc           TEXT   NOT NULL,
    request_hash  TEXT   NOT NULL,
    resource      TEXT   NOT NULL,
    created_at    BIGINT NOT NULL,
    CONSTRAINT request_ids_pkey PRIMARY KEY (caller, request_id)
);
CREATE INDEX request_ids_created_idx ON request_ids (created_at);
