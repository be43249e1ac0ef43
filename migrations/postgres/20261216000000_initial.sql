-- kerb's schema on PostgreSQL: the SQLite schema (`migrations/sqlite/`) with every integer
-- BIGINT, `seq` drawn from a sequence (concurrent inserts from several API processes), and the
-- lease epochs and claim history of SQLite's second migration. Timestamps are fixed-width UTC
-- text (`YYYY-MM-DDTHH:MM:SS.mmmZ`), as in SQLite, so text order is time order in both.

CREATE TABLE jobs (
    id                TEXT PRIMARY KEY NOT NULL,
    -- Submission order: timestamps tie within a millisecond, this does not.
    seq               BIGSERIAL NOT NULL UNIQUE,
    kind              TEXT NOT NULL CHECK (kind IN ('train', 'eval')),
    status            TEXT NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    priority          BIGINT NOT NULL DEFAULT 0,
    -- The normalised submission (what the client asked for), as JSON text.
    request           TEXT NOT NULL,
    -- The resolved hyperparameters (train) or evaluation settings (eval), as JSON text.
    settings          TEXT NOT NULL,
    seed              BIGINT NOT NULL,
    total_episodes    BIGINT NOT NULL,
    submission_id     TEXT UNIQUE,
    -- Lease: who runs the job, until when, and how often it was claimed.
    lease_owner       TEXT,
    lease_expires_at  TEXT,
    heartbeat_at      TEXT,
    attempts          BIGINT NOT NULL DEFAULT 0,
    lease_epoch       BIGINT NOT NULL DEFAULT 0,
    cancel_requested  BIGINT NOT NULL DEFAULT 0,
    -- Progress, kept on the row so listing jobs needs no aggregation.
    episodes_done     BIGINT NOT NULL DEFAULT 0,
    global_step       BIGINT NOT NULL DEFAULT 0,
    latest_return     DOUBLE PRECISION,
    best_return       DOUBLE PRECISION,
    error             TEXT,
    queued_at         TEXT NOT NULL,
    started_at        TEXT,
    finished_at       TEXT,
    created_at        TEXT NOT NULL,
    updated_at        TEXT NOT NULL
);

CREATE INDEX jobs_claim_order ON jobs (status, priority, queued_at, seq);

CREATE TABLE episodes (
    job_id            TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    episode           BIGINT NOT NULL,
    seed              BIGINT NOT NULL,
    steps             BIGINT NOT NULL,
    decisions         BIGINT NOT NULL,
    episodic_return   DOUBLE PRECISION NOT NULL,
    clipped_return    DOUBLE PRECISION,
    tiles_visited     BIGINT NOT NULL,
    total_tiles       BIGINT NOT NULL,
    exploration_rate  DOUBLE PRECISION NOT NULL,
    td_loss           DOUBLE PRECISION,
    q_values          DOUBLE PRECISION,
    global_step       BIGINT NOT NULL,
    wall_time_s       DOUBLE PRECISION NOT NULL,
    end_reason        TEXT NOT NULL,
    -- The lease epoch the row was last written under.
    lease_epoch       BIGINT,
    created_at        TEXT NOT NULL,
    updated_at        TEXT NOT NULL,
    -- A resumed run re-reports the episodes after its last checkpoint: stored once.
    UNIQUE (job_id, episode)
);

CREATE TABLE checkpoints (
    id                TEXT PRIMARY KEY NOT NULL,
    job_id            TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    kind              TEXT NOT NULL CHECK (kind IN ('latest', 'periodic', 'best')),
    episode           BIGINT NOT NULL,
    global_step       BIGINT NOT NULL,
    path              TEXT NOT NULL,
    size_bytes        BIGINT NOT NULL,
    eval_mean_return  DOUBLE PRECISION,
    -- The lease epoch the row was last written under.
    lease_epoch       BIGINT,
    created_at        TEXT NOT NULL,
    updated_at        TEXT NOT NULL,
    UNIQUE (job_id, kind, episode)
);

CREATE TABLE evaluations (
    job_id            TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    episode           BIGINT NOT NULL,
    rules             TEXT NOT NULL,
    count             BIGINT NOT NULL,
    max_return        DOUBLE PRECISION NOT NULL,
    min_return        DOUBLE PRECISION NOT NULL,
    mean_return       DOUBLE PRECISION NOT NULL,
    std_return        DOUBLE PRECISION NOT NULL,
    variance_return   DOUBLE PRECISION NOT NULL,
    -- The lease epoch the row was last written under.
    lease_epoch       BIGINT,
    created_at        TEXT NOT NULL,
    updated_at        TEXT NOT NULL,
    UNIQUE (job_id, episode, rules)
);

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
