-- Issue 15. Never edit once shipped.
-- How many committed writes changed what a Fuse stream opens on for this
-- recipient (active version, wear evidence, the recipient itself), bumped in
-- the same transaction as the write: a cache of compiled calibrations in any
-- process (one server, or replicas on PostgreSQL) compares it to know it is
-- current. It replaces an in-process counter that another process never saw.
ALTER TABLE recipients ADD COLUMN generation INTEGER NOT NULL DEFAULT 0;
