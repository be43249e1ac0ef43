-- A run whose policy is `distil-K` records one more checkpoint after training: the student it
-- taught, kind 'distilled'. SQLite cannot change a CHECK constraint in place, so the table is
-- copied into one that allows the new kind, row for row.
CREATE TABLE checkpoints_with_distilled (
    id                TEXT PRIMARY KEY NOT NULL,
    job_id            TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    kind              TEXT NOT NULL CHECK (kind IN ('latest', 'periodic', 'best', 'distilled')),
    episode           BIGINT NOT NULL,
    global_step       BIGINT NOT NULL,
    path              TEXT NOT NULL,
    size_bytes        BIGINT NOT NULL,
    eval_mean_return  DOUBLE PRECISION,
    created_at        TEXT NOT NULL,
    updated_at        TEXT NOT NULL,
    lease_epoch       BIGINT,
    UNIQUE (job_id, kind, episode)
);

INSERT INTO checkpoints_with_distilled (id, job_id, kind, episode, global_step, path,
    size_bytes, eval_mean_return, created_at, updated_at, lease_epoch)
SELECT id, job_id, kind, episode, global_step, path, size_bytes, eval_mean_return, created_at,
    updated_at, lease_epoch
FROM checkpoints;

DROP TABLE checkpoints;
ALTER TABLE checkpoints_with_distilled RENAME TO checkpoints;
