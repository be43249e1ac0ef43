-- The database's clock: every timestamp becomes TIMESTAMPTZ, set by the server's `now()` in the
-- statement that writes it, never by the clock of the process that sends the statement. Leases,
-- heartbeats and expiries were text from each worker's own clock, so one machine whose clock ran
-- ahead saw every live lease as expired and took the job over, and a lease it wrote outlived it
-- by its skew. The stored text (fixed-width UTC, `YYYY-MM-DDTHH:MM:SS.mmmZ`) casts to the same
-- instant, so every existing row keeps its times; the indexes on these columns are rebuilt.

ALTER TABLE jobs
    ALTER COLUMN lease_expires_at TYPE TIMESTAMPTZ USING lease_expires_at::timestamptz,
    ALTER COLUMN heartbeat_at TYPE TIMESTAMPTZ USING heartbeat_at::timestamptz,
    ALTER COLUMN queued_at TYPE TIMESTAMPTZ USING queued_at::timestamptz,
    ALTER COLUMN started_at TYPE TIMESTAMPTZ USING started_at::timestamptz,
    ALTER COLUMN finished_at TYPE TIMESTAMPTZ USING finished_at::timestamptz,
    ALTER COLUMN created_at TYPE TIMESTAMPTZ USING created_at::timestamptz,
    ALTER COLUMN updated_at TYPE TIMESTAMPTZ USING updated_at::timestamptz;

ALTER TABLE episodes
    ALTER COLUMN created_at TYPE TIMESTAMPTZ USING created_at::timestamptz,
    ALTER COLUMN updated_at TYPE TIMESTAMPTZ USING updated_at::timestamptz;

ALTER TABLE checkpoints
    ALTER COLUMN created_at TYPE TIMESTAMPTZ USING created_at::timestamptz,
    ALTER COLUMN updated_at TYPE TIMESTAMPTZ USING updated_at::timestamptz;

ALTER TABLE evaluations
    ALTER COLUMN created_at TYPE TIMESTAMPTZ USING created_at::timestamptz,
    ALTER COLUMN updated_at TYPE TIMESTAMPTZ USING updated_at::timestamptz;

ALTER TABLE claims
    ALTER COLUMN claimed_at TYPE TIMESTAMPTZ USING claimed_at::timestamptz,
    ALTER COLUMN ended_at TYPE TIMESTAMPTZ USING ended_at::timestamptz;

ALTER TABLE experiments
    ALTER COLUMN created_at TYPE TIMESTAMPTZ USING created_at::timestamptz,
    ALTER COLUMN updated_at TYPE TIMESTAMPTZ USING updated_at::timestamptz;
