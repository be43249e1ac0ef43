-- A run whose policy is `distil-K` records one more checkpoint after training: the student it
-- taught, kind 'distilled'.
ALTER TABLE checkpoints DROP CONSTRAINT checkpoints_kind_check;
ALTER TABLE checkpoints
    ADD CONSTRAINT checkpoints_kind_check
    CHECK (kind IN ('latest', 'periodic', 'best', 'distilled'));
