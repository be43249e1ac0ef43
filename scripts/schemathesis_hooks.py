"""Schemathesis hooks for kerb (loaded by scripts/schemathesis.sh).

A train job's hyperparameters are checked per key against the schema in api/openapi.yaml, and
then by three rules between keys that JSON Schema cannot state, each read after the preset's
values are applied (the spec's TrainSubmission describes them). A body that breaks one is
refused with a 422 as documented, so it is not "valid data"; this hook keeps such bodies out of
the generated train submissions. For keys a body leaves to the preset it relies on facts about
every preset that kerb-agent's test `presets_keep_the_schemathesis_hook_conservative` asserts:
buffers of at least 4096 transitions (the largest batch), ε starting at 1 and ending at most
at 0.05. Where a body might break a rule it is dropped, so the hook only ever narrows what is
generated.
"""

import schemathesis

LARGEST_BATCH = 4096
LARGEST_PRESET_FINAL_EPS = 0.05


def keeps_the_rules_between_keys(hp):
    """Whether an override object keeps all three rules whatever the preset."""
    batch, buffer = hp.get("batch_size"), hp.get("buffer_size")
    if buffer is not None and buffer < (batch if batch is not None else LARGEST_BATCH):
        return False
    initial, final = hp.get("exploration_initial_eps"), hp.get("exploration_final_eps")
    if initial is not None and initial < (final if final is not None else LARGEST_PRESET_FINAL_EPS):
        return False
    rate, steps = hp.get("learning_rate_final"), hp.get("learning_rate_decay_steps")
    if rate is not None and (steps is None or steps < 1):
        return False
    # A preset with a decaying rate refuses 0 steps unless the body also stops the decay.
    if steps is not None and steps < 1 and not ("learning_rate_final" in hp and rate is None):
        return False
    return True


@schemathesis.hook
def filter_body(ctx, body):
    operation = getattr(ctx, "operation", None)
    if operation is None or (operation.method.upper(), operation.path) != ("POST", "/v1/jobs"):
        return True
    if not isinstance(body, dict) or body.get("kind") != "train":
        return True
    hp = body.get("hyperparameters")
    if not isinstance(hp, dict):
        return True
    return keeps_the_rules_between_keys(hp)
