-- Experiments: a spec (arms × seeds, the evaluation protocol, a decision) stored before any of
-- its jobs exist and never changed after. Its jobs name it (`jobs.experiment_id`) and carry
-- submission ids made from it (`experiment/<id>/train/<arm>/seed-<seed>`,
-- `experiment/<id>/eval/<arm>/seed-<seed>/<tracks>`), so making them again is a no-op and an
-- experiment is this row and its jobs: nothing of it lives in a process's memory.
CREATE TABLE experiments (
    id                TEXT PRIMARY KEY NOT NULL,
    name              TEXT NOT NULL,
    -- The validated spec, as JSON text.
    spec              TEXT NOT NULL,
    -- 1 once a cancel was asked for: no further job is created.
    cancel_requested  BIGINT NOT NULL DEFAULT 0,
    created_at        TEXT NOT NULL,
    updated_at        TEXT NOT NULL
);

CREATE INDEX experiments_created ON experiments (created_at);

-- The experiment a job belongs to (none for a job submitted on its own).
ALTER TABLE jobs ADD COLUMN experiment_id TEXT;
CREATE INDEX jobs_experiment ON jobs (experiment_id);
