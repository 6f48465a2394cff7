-- Fuse recordings stored in chunks as they stream (issue 14). Never edit once shipped.
-- A recording's session exists from its first chunk: 'recording' while the
-- stream is open, 'complete' when it ended, 'interrupted' when the process
-- stopped first (set at the next start; the chunks stored before are kept).
-- Every other session is written whole, 'complete'.
ALTER TABLE sessions ADD COLUMN state TEXT NOT NULL DEFAULT 'complete'
    CHECK (state IN ('recording', 'complete', 'interrupted'));
CREATE INDEX sessions_recording_idx ON sessions (state) WHERE state = 'recording';
