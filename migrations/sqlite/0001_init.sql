-- trunkcal schema, version 1. Never edit this file once it has shipped: add 0002_….sql.
--
-- Conventions: times are INTEGER unix milliseconds; ids are 32-char lowercase hex
-- (uuid v4, simple form); `seq INTEGER PRIMARY KEY` is the rowid alias that keyset
-- pagination walks, so it must never be reused (ids are what the API exposes).
-- Every table that belongs to a recipient cascades from `recipients` on delete.

CREATE TABLE recipients (
    seq            INTEGER PRIMARY KEY,
    id             TEXT    NOT NULL,
    external_code  TEXT    NOT NULL,
    display_name   TEXT    NOT NULL,
    notes          TEXT    NOT NULL DEFAULT '',
    created_at     INTEGER NOT NULL,
    updated_at     INTEGER NOT NULL,
    -- The calibration that is served; NULL until one is activated. The composite key
    -- makes the database refuse a version that does not exist for this recipient.
    active_version INTEGER,
    CONSTRAINT recipients_id_key UNIQUE (id),
    CONSTRAINT recipients_external_code_key UNIQUE (external_code),
    CONSTRAINT recipients_active_version_fkey FOREIGN KEY (id, active_version)
        REFERENCES calibrations (recipient_id, version)
);

-- The sensors a recipient wears, in their declared order.
CREATE TABLE recipient_sensors (
    recipient_id TEXT    NOT NULL,
    position     INTEGER NOT NULL,
    name         TEXT    NOT NULL,
    site         TEXT    NOT NULL,
    CONSTRAINT recipient_sensors_pkey PRIMARY KEY (recipient_id, position),
    CONSTRAINT recipient_sensors_name_key UNIQUE (recipient_id, name),
    CONSTRAINT recipient_sensors_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);

CREATE TABLE sessions (
    seq              INTEGER PRIMARY KEY,
    id               TEXT    NOT NULL,
    recipient_id     TEXT    NOT NULL,
    kind             TEXT    NOT NULL CHECK (kind IN ('mocap', 'goniometer', 'wear')),
    sample_rate_hz   REAL    NOT NULL,
    -- JSON array of sensor names: the order of the readings inside every chunk.
    sensors_json     TEXT    NOT NULL,
    recorded_at      INTEGER NOT NULL,
    notes            TEXT    NOT NULL DEFAULT '',
    created_at       INTEGER NOT NULL,
    -- Summary computed once at insert, so listings never decode frames.
    frame_count      INTEGER NOT NULL CHECK (frame_count > 0),
    trial_count      INTEGER NOT NULL,
    duration_s       REAL    NOT NULL,
    reference_frames INTEGER NOT NULL,
    CONSTRAINT sessions_id_key UNIQUE (id),
    CONSTRAINT sessions_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);
CREATE INDEX sessions_recipient_recorded_idx ON sessions (recipient_id, recorded_at);

-- Frames of a session in blocks of up to 4096 (codec: server/src/store/frames.rs).
-- `bytes` holds frame_count × (30 + 24 × sensors) bytes; crc32 is the IEEE CRC of bytes.
CREATE TABLE session_chunks (
    session_id  TEXT    NOT NULL,
    seq         INTEGER NOT NULL CHECK (seq >= 0),
    frame_count INTEGER NOT NULL CHECK (frame_count > 0),
    bytes       BLOB    NOT NULL,
    crc32       INTEGER NOT NULL,
    CONSTRAINT session_chunks_pkey PRIMARY KEY (session_id, seq),
    CONSTRAINT session_chunks_session_fkey FOREIGN KEY (session_id)
        REFERENCES sessions (id) ON DELETE CASCADE
);

-- Versions 1, 2, 3, … per recipient. A calibration is immutable once written.
CREATE TABLE calibrations (
    recipient_id          TEXT    NOT NULL,
    version               INTEGER NOT NULL CHECK (version >= 1),
    -- The job that produced it; UNIQUE so a job can never make two versions.
    job_id                TEXT    NOT NULL,
    spec_json             TEXT    NOT NULL,
    document_json         TEXT    NOT NULL,
    default_fusion        TEXT    NOT NULL,
    training_metrics_json TEXT    NOT NULL,
    test_metrics_json     TEXT,
    warnings_json         TEXT    NOT NULL,
    created_at            INTEGER NOT NULL,
    CONSTRAINT calibrations_pkey PRIMARY KEY (recipient_id, version),
    CONSTRAINT calibrations_job_id_key UNIQUE (job_id),
    CONSTRAINT calibrations_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);

-- Audit trail: who made which version active, and when.
CREATE TABLE calibration_activations (
    seq          INTEGER PRIMARY KEY,
    recipient_id TEXT    NOT NULL,
    version      INTEGER NOT NULL,
    activated_at INTEGER NOT NULL,
    actor        TEXT    NOT NULL,
    CONSTRAINT calibration_activations_calibration_fkey FOREIGN KEY (recipient_id, version)
        REFERENCES calibrations (recipient_id, version) ON DELETE CASCADE
);
CREATE INDEX calibration_activations_calibration_idx
    ON calibration_activations (recipient_id, version);

-- The job queue. A job is `running` exactly while some worker holds its lease.
CREATE TABLE jobs (
    seq                 INTEGER PRIMARY KEY,
    id                  TEXT    NOT NULL,
    recipient_id        TEXT    NOT NULL,
    state               TEXT    NOT NULL
        CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    spec_json           TEXT    NOT NULL,
    progress            REAL    NOT NULL DEFAULT 0 CHECK (progress >= 0 AND progress <= 1),
    stage               TEXT    NOT NULL,
    error               TEXT,
    calibration_version INTEGER,
    attempts            INTEGER NOT NULL DEFAULT 0,
    lease_owner         TEXT,
    lease_expires_at    INTEGER,
    -- Lease length chosen at claim time; every progress report renews by this much.
    lease_ms            INTEGER,
    cancel_requested    INTEGER NOT NULL DEFAULT 0 CHECK (cancel_requested IN (0, 1)),
    created_at          INTEGER NOT NULL,
    started_at          INTEGER,
    finished_at         INTEGER,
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
