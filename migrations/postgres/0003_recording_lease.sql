-- Fuse recordings carry an owner and a lease, like jobs (issue 15); the same
-- columns as migrations/sqlite/0010. Never edit once shipped.
ALTER TABLE sessions ADD COLUMN recording_owner TEXT;
ALTER TABLE sessions ADD COLUMN recording_lease_expires_at BIGINT;
