-- Drift monitoring and recalibration requests (issue 6). Never edit once shipped.

-- Everyday-wear evidence, one row per wear recording (an uploaded `wear`
-- session or a Fuse stream): its still-window summaries, so drift analysis
-- over months never reads raw frames. `session_id` points at the raw
-- recording while retention keeps it (no foreign key: retention deletes the
-- session and keeps the summary).
CREATE TABLE wear_summaries (
    seq           INTEGER PRIMARY KEY,
    id            TEXT    NOT NULL,
    recipient_id  TEXT    NOT NULL,
    source        TEXT    NOT NULL CHECK (source IN ('upload', 'fuse')),
    session_id    TEXT,
    -- JSON array of sensor names: the order of every window's readings.
    sensors_json  TEXT    NOT NULL,
    started_at    INTEGER NOT NULL,
    ended_at      INTEGER NOT NULL,
    frame_count   INTEGER NOT NULL CHECK (frame_count >= 0),
    window_count  INTEGER NOT NULL CHECK (window_count >= 0),
    -- JSON array of engine::drift::StillWindow.
    windows_json  TEXT    NOT NULL,
    created_at    INTEGER NOT NULL,
    CONSTRAINT wear_summaries_id_key UNIQUE (id),
    CONSTRAINT wear_summaries_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE
);
CREATE INDEX wear_summaries_recipient_time_idx ON wear_summaries (recipient_id, started_at);
CREATE UNIQUE INDEX wear_summaries_session_idx ON wear_summaries (session_id)
    WHERE session_id IS NOT NULL;

-- Recalibration requests from the phone app, resolved by the clinic. The
-- state shown to clients also follows the job (calibrating → review).
CREATE TABLE recalibration_requests (
    seq                 INTEGER PRIMARY KEY,
    id                  TEXT    NOT NULL,
    recipient_id        TEXT    NOT NULL,
    reason              TEXT    NOT NULL,
    requested_by        TEXT    NOT NULL,
    created_at          INTEGER NOT NULL,
    -- The goniometer session that answered it and the job it started.
    session_id          TEXT,
    job_id              TEXT,
    resolved_at         INTEGER,
    resolved_by         TEXT,
    resolution          TEXT,
    CONSTRAINT recalibration_requests_id_key UNIQUE (id),
    CONSTRAINT recalibration_requests_recipient_fkey FOREIGN KEY (recipient_id)
        REFERENCES recipients (id) ON DELETE CASCADE,
    CONSTRAINT recalibration_requests_job_fkey FOREIGN KEY (job_id)
        REFERENCES jobs (id) ON DELETE SET NULL,
    CONSTRAINT recalibration_requests_resolved_check CHECK (
        (resolved_at IS NULL) = (resolved_by IS NULL)
    )
);
-- At most one unresolved request per recipient.
CREATE UNIQUE INDEX recalibration_requests_one_open_idx
    ON recalibration_requests (recipient_id) WHERE resolved_at IS NULL;
CREATE INDEX recalibration_requests_recipient_seq_idx
    ON recalibration_requests (recipient_id, seq);
