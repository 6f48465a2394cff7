-- Retries that do not duplicate (issue 10, Google AIP-155). Never edit once shipped.

-- One row per client-chosen request_id that completed a mutating RPC,
-- written in the same transaction as what the RPC did, so a retry (even
-- after a crash between the commit and the reply) finds it and gets the
-- first result back instead of acting twice.
--
-- `caller` is the authenticated principal (`token:{id}`, or `local`): one
-- caller's id never answers another caller's request. `request_hash` is the
-- SHA-256 (hex) of the RPC name and the request without its request_id: the
-- same id with another request is refused. `resource` is the name of what
-- the first call made or changed (`recipients/{r}`, `jobs/{j}`, …). Rows
-- older than the retention (30 days, `store::requests::RETENTION`) are no
-- longer honoured and are deleted by later writes.
CREATE TABLE request_ids (
    caller        TEXT    NOT NULL,
    request_id    TEXT    NOT NULL,
    rpc           TEXT    NOT NULL,
    request_hash  TEXT    NOT NULL,
    resource      TEXT    NOT NULL,
    created_at    INTEGER NOT NULL,
    CONSTRAINT request_ids_pkey PRIMARY KEY (caller, request_id)
);
CREATE INDEX request_ids_created_idx ON request_ids (created_at);
