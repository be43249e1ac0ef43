-- Fencing: every claim gives the job a new lease epoch, and every write a worker makes on a
-- job's behalf names the epoch it holds; the database refuses a write whose epoch is no longer
-- the job's (see `Store::fence`). Claims are recorded, so who held a job when can be checked.
ALTER TABLE jobs ADD COLUMN lease_epoch BIGINT NOT NULL DEFAULT 0;

-- The lease epoch each row was last written under, so that a row can be traced to the claim
-- that wrote it.
ALTER TABLE episodes ADD COLUMN lease_epoch BIGINT;
ALTER TABLE checkpoints ADD COLUMN lease_epoch BIGINT;
ALTER TABLE evaluations ADD COLUMN lease_epoch BIGINT;

CREATE TABLE claims (
    job_id      TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    -- The job's lease epoch this claim gave it.
    epoch       BIGINT NOT NULL,
    owner       TEXT NOT NULL,
    claimed_at  TEXT NOT NULL,
    -- When the lease ended: released by its owner, or the moment it expired.
    ended_at    TEXT,
    -- The status a release left, or 'expired'.
    outcome     TEXT,
    PRIMARY KEY (job_id, epoch)
);
