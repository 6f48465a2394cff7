-- Fuse recordings carry an owner and a lease, like jobs (issue 15). Never edit once shipped.
-- The replica streaming a recording renews its lease while the stream is open;
-- any replica marks a recording whose lease lapsed 'interrupted' (its committed
-- chunks are kept). NULL for every session that is not a live recording.
ALTER TABLE sessions ADD COLUMN recording_owner TEXT;
ALTER TABLE sessions ADD COLUMN recording_lease_expires_at INTEGER;
