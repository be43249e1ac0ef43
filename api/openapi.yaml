openapi: 3.1.0
info:
  title: kerb
  version: 0.1.0
  description: |
    Train and evaluate Double DQN agents on kerb's CarRacing. Every error body is
    `{"error": {"code", "message", "field"?}}`. When the service runs with a token,
    every `/v1` route needs `Authorization: Bearer <token>`.
servers:
  - url: http://127.0.0.1:8080
security:
  - bearer: []
paths:
  /healthz:
    get:
      summary: Liveness probe.
      security: []
      responses:
        "200": { description: Alive., content: { application/json: { schema: { $ref: "#/components/schemas/Status" } } } }
  /readyz:
    get:
      summary: Readiness probe (database reachable, migrations applied).
      security: []
      responses:
        "200": { description: Ready., content: { application/json: { schema: { $ref: "#/components/schemas/Status" } } } }
        "503": { $ref: "#/components/responses/Error" }
  /metrics:
    get:
      summary: Prometheus metrics (jobs by status, episodes, env steps, HTTP requests and latencies).
      security: []
      responses:
        "200": { description: OpenMetrics text (Prometheus scrapes it)., content: { application/openmetrics-text: { schema: { type: string } } } }
  /:
    get:
      summary: The dashboard (docs/SERVICE.md#dashboard), a page whose scripts call this API with the token the user gives it.
      security: []
      responses:
        "200": { description: The page., content: { text/html: { schema: { type: string } } } }
        "400": { $ref: "#/components/responses/Error" }
  /ui/{file}:
    get:
      summary: A script or style sheet of the dashboard, embedded in the binary.
      security: []
      parameters: [{ name: file, in: path, required: true, schema: { type: string } }]
      responses:
        "200": { description: The file., content: { text/javascript: { schema: { type: string } }, text/css: { schema: { type: string } } } }
        "400": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
  /v1/jobs:
    post:
      summary: Submit a training or evaluation job.
      requestBody:
        required: true
        content: { application/json: { schema: { $ref: "#/components/schemas/Submission" } } }
      responses:
        "201": { description: Created., content: { application/json: { schema: { $ref: "#/components/schemas/Job" } } } }
        "200": { description: The same submission_id and body were seen before; the earlier job., content: { application/json: { schema: { $ref: "#/components/schemas/Job" } } } }
        "400": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "413": { $ref: "#/components/responses/Error" }
        "415": { $ref: "#/components/responses/Error" }
        "422": { $ref: "#/components/responses/Error" }
    get:
      summary: List jobs, newest first, with cursor pagination.
      parameters:
        - { name: status, in: query, schema: { $ref: "#/components/schemas/JobStatus" } }
        - { name: kind, in: query, schema: { type: string, enum: [train, eval] } }
        - { name: limit, in: query, schema: { type: integer, minimum: 1, maximum: 100, default: 20 } }
        - { name: cursor, in: query, description: "next_cursor of the previous page (the id of its last job; one that names no job is a 404).", schema: { type: string, minLength: 1 } }
      responses:
        "200":
          description: A page of jobs.
          content:
            application/json:
              schema:
                type: object
                required: [jobs, next_cursor]
                properties:
                  jobs: { type: array, items: { $ref: "#/components/schemas/Job" } }
                  next_cursor: { type: [string, "null"] }
        "400": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
  /v1/jobs.csv:
    get:
      summary: One CSV row per job with its hyperparameters and best return.
      responses:
        "200": { description: CSV., content: { text/csv: { schema: { type: string } } } }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    get:
      summary: One job with progress, returns, lease and timestamps.
      responses:
        "200": { description: The job., content: { application/json: { schema: { $ref: "#/components/schemas/Job" } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
    delete:
      summary: Delete a finished job and its files.
      responses:
        "204": { description: Deleted. }
        "404": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/cancel:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    post:
      summary: Cancel; a running job stops at the next step boundary after a checkpoint.
      responses:
        "200": { description: The job (still running until its run stops)., content: { application/json: { schema: { $ref: "#/components/schemas/Job" } } } }
        "404": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/resume:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    post:
      summary: Re-queue a cancelled or failed training job from its latest checkpoint.
      responses:
        "200": { description: The queued job., content: { application/json: { schema: { $ref: "#/components/schemas/Job" } } } }
        "404": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/episodes:
    parameters: [{ $ref: "#/components/parameters/JobId" }, { $ref: "#/components/parameters/Format" }]
    get:
      summary: The job's episodes (JSON, or CSV with `Accept text/csv` or `format=csv`).
      responses:
        "200":
          description: Episodes in order.
          content:
            application/json:
              schema:
                type: object
                properties: { episodes: { type: array, items: { $ref: "#/components/schemas/EpisodeRecord" } } }
            text/csv: { schema: { type: string } }
        "404": { $ref: "#/components/responses/Error" }
        "400": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/summary:
    parameters: [{ $ref: "#/components/parameters/JobId" }, { $ref: "#/components/parameters/Format" }]
    get:
      summary: Max, min, mean, std and variance of the episode returns.
      responses:
        "200":
          description: Statistics.
          content:
            application/json: { schema: { $ref: "#/components/schemas/ReturnSummary" } }
            text/csv: { schema: { type: string } }
        "404": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "400": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/events:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    get:
      summary: Server-Sent Events (status, episode, checkpoint, evaluation); ends when the job finishes or the service stops.
      description: |
        First the stored history after the resume point (episodes, evaluations, checkpoints, in
        order), then the current status, then live events. Every event has an `id`
        (`<episodes completed>.<rank>`); reconnecting with `Last-Event-ID`, or `?since=<id>`,
        sends exactly the events after it. Without either the stream starts at the beginning.
      parameters:
        - { name: since, in: query, description: Resume after this event id (wins over Last-Event-ID)., schema: { type: string, pattern: '^[0-9]{1,19}\.[0-5]$' } }
        - { name: Last-Event-ID, in: header, description: "The id of the last event the client saw. One that is not an event id of this server's cannot be followed, and the stream starts at the beginning.", schema: { type: string } }
      responses:
        "200":
          description: |
            An event stream with keep-alive comments. Each event's `data` is the JSON
            `{"type": <event>, "job_id", ...}`: `status` carries `status`; `episode` a
            `record` with the episode's statistics; `checkpoint` a `checkpoint_id` and a
            `record` with `kind`, `episode`, `global_step`, `eval_mean_return` and its
            `download` path; `evaluation` a `record` with the evaluation's summary.
          content:
            text/event-stream:
              schema:
                type: object
                required: [event, data, id]
                properties:
                  event: { type: string, enum: [status, episode, checkpoint, evaluation] }
                  id: { type: string, pattern: '^[0-9]{1,19}\.[0-5]$' }
                  data: { type: string, contentMediaType: application/json }
        "400": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/checkpoints:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    get:
      summary: The job's checkpoints.
      responses:
        "200":
          description: Checkpoints.
          content:
            application/json:
              schema:
                type: object
                properties: { checkpoints: { type: array, items: { $ref: "#/components/schemas/Checkpoint" } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/curve.png:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    get:
      summary: Learning curve (return per episode, moving average, evaluation points).
      responses:
        "200": { description: PNG image., content: { image/png: { schema: { type: string, contentEncoding: binary } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/curve.svg:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    get:
      summary: The same learning curve as an SVG document.
      responses:
        "200": { description: SVG image., content: { image/svg+xml: { schema: { type: string } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/jobs/{id}/replay.gif:
    parameters: [{ $ref: "#/components/parameters/JobId" }]
    get:
      summary: The first episode of a recorded eval job.
      responses:
        "200": { description: GIF animation., content: { image/gif: { schema: { type: string, contentEncoding: binary } } } }
        "404": { $ref: "#/components/responses/Error" }
        "409": { description: "The job has no replay (only finished eval jobs submitted with `record: true` have one).", content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/checkpoints/{id}:
    parameters: [{ name: id, in: path, required: true, schema: { type: string } }]
    get:
      summary: Download a checkpoint (safetensors).
      responses:
        "200": { description: The file., content: { application/octet-stream: { schema: { type: string, contentEncoding: binary } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/experiments:
    post:
      summary: Run an experiment (arms × seeds, each run's policy evaluated, the arms compared) on the service's workers.
      description: >-
        The spec is stored before any job is made and never changes. Each arm's seed becomes a
        training job (arms that differ only in their policy rule share one), each finished
        training an eval job per track set playing the arm's policy; the jobs are ordinary jobs,
        with submission ids `experiment/<id>/...`. The summary is the one `kerb experiment run`
        computes from the same spec.
      requestBody:
        required: true
        content: { application/json: { schema: { $ref: "#/components/schemas/ExperimentSpec" } } }
      responses:
        "201": { description: Created; its training jobs are queued., content: { application/json: { schema: { $ref: "#/components/schemas/Experiment" } } } }
        "400": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "413": { $ref: "#/components/responses/Error" }
        "415": { $ref: "#/components/responses/Error" }
        "422": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
    get:
      summary: Every experiment, newest first, with its status and how many of its runs are done.
      responses:
        "200":
          description: The experiments.
          content:
            application/json:
              schema:
                type: object
                required: [experiments]
                properties:
                  experiments:
                    type: array
                    items:
                      type: object
                      required: [id, name, status, created_at, runs_done, runs_total]
                      properties:
                        id: { type: string }
                        name: { type: string }
                        status: { $ref: "#/components/schemas/ExperimentStatus" }
                        created_at: { type: string }
                        runs_done: { type: integer }
                        runs_total: { type: integer }
        "400": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/experiments/{id}:
    parameters: [{ $ref: "#/components/parameters/ExperimentId" }]
    get:
      summary: One experiment, its runs (jobs, policies) and its summary.
      responses:
        "200": { description: The experiment., content: { application/json: { schema: { $ref: "#/components/schemas/Experiment" } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
    delete:
      summary: Delete an experiment, its jobs and their files.
      description: >-
        Refused with 409 `invalid_state` while a job of it has not finished (cancel the
        experiment first) and while another experiment extends it (its runs are that one's too).
      responses:
        "204": { description: Deleted. }
        "404": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/experiments/{id}/report.md:
    parameters: [{ $ref: "#/components/parameters/ExperimentId" }]
    get:
      summary: The summary as Markdown tables, as `kerb experiment report` prints them.
      responses:
        "200": { description: Markdown., content: { text/markdown: { schema: { type: string } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/experiments/{id}/cancel:
    parameters: [{ $ref: "#/components/parameters/ExperimentId" }]
    post:
      summary: Cancel an experiment; its queued and running jobs are cancelled and no further job is made.
      responses:
        "200": { description: The experiment., content: { application/json: { schema: { $ref: "#/components/schemas/Experiment" } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
  /v1/experiments/{id}/resume:
    parameters: [{ $ref: "#/components/parameters/ExperimentId" }]
    post:
      summary: Resume an experiment; it makes jobs again, its cancelled and failed trainings resume from their checkpoints, its cancelled and failed evaluations are made again.
      responses:
        "200": { description: The experiment., content: { application/json: { schema: { $ref: "#/components/schemas/Experiment" } } } }
        "404": { $ref: "#/components/responses/Error" }
        "401": { $ref: "#/components/responses/Error" }
        "503": { $ref: "#/components/responses/Error" }
components:
  securitySchemes:
    bearer: { type: http, scheme: bearer }
  parameters:
    JobId: { name: id, in: path, required: true, schema: { type: string, format: uuid } }
    ExperimentId: { name: id, in: path, required: true, schema: { type: string, format: uuid } }
    Format: { name: format, in: query, schema: { type: string, enum: [json, csv] } }
  responses:
    Error:
      description: An error.
      content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } }
  schemas:
    # Generated from kerb-agent's `run::presets::hyperparameter_schema` (the ranges the server
    # checks against); the `openapi` test fails, printing the new block, when they drift.
    Hyperparameters:
      {
        "additionalProperties": false,
        "properties": {
          "action_repeat": {
            "description": "Env frames per decision (the action is repeated; rewards are summed).",
            "maximum": 16,
            "minimum": 1,
            "type": "integer"
          },
          "adam_epsilon": {
            "description": "Adam ε (Keras 1e-7, PyTorch 1e-8).",
            "maximum": 1.0,
            "minimum": 1e-12,
            "type": "number"
          },
          "augment_shift": {
            "default": 0,
            "description": "Pixels a replayed state may move on each axis (`augment_shift`): each state and next\nstate of a drawn batch is padded by this many pixels repeating its edge and cropped\nback at a random offset (DrQ's random shift). 0 (the default, and the seed code): the\nstates as stored.",
            "maximum": 16,
            "minimum": 0,
            "type": "integer"
          },
          "batch_size": {
            "description": "Transitions per gradient step (`batch_size`), at most [`MAX_BATCH`].",
            "maximum": 512,
            "minimum": 1,
            "type": "integer"
          },
          "buffer_size": {
            "description": "Replay capacity in transitions (`buffer_size`), at least [`MAX_BATCH`], so every batch\nfits every buffer.",
            "maximum": 2000000,
            "minimum": 512,
            "type": "integer"
          },
          "checkpoint_interval": {
            "description": "Keep a periodic checkpoint every this many episodes (the latest is kept after each).",
            "maximum": 1000000,
            "minimum": 1,
            "type": "integer"
          },
          "distil_updates": {
            "default": 30000,
            "description": "Adam steps a `distil-K` policy's student takes after training (no other rule reads\nit).",
            "maximum": 10000000,
            "minimum": 1,
            "type": "integer"
          },
          "domain_randomize": {
            "default": false,
            "description": "Train on Gymnasium's domain-randomised colours: every training episode's road,\nbackground and grass colours drawn at its reset, before its track (so its tracks are\nother than a plain run's). Validations play the default colours, as the test tracks\ndo; an evaluation plays random ones when it asks (`kerb eval --domain-randomize`, an\neval job's `domain_randomize`).",
            "type": "boolean"
          },
          "early_stop_after": {
            "default": 0,
            "description": "Episodes before which no early stop is made, however long the best has stood: early\nin training the validation mean can sit still while the agent is still exploring.",
            "maximum": 1000000,
            "minimum": 0,
            "type": "integer"
          },
          "early_stop_patience": {
            "default": null,
            "description": "Stop training once this many evaluations in a row have not beaten the best one (whose\ncheckpoint is kept as `best`); none: train every episode of the budget.",
            "maximum": 1000000,
            "minimum": 1,
            "type": [
              "integer",
              "null"
            ]
          },
          "episodes": {
            "description": "Training episodes.",
            "maximum": 1000000,
            "minimum": 1,
            "type": "integer"
          },
          "eval_action_repeat": {
            "default": null,
            "description": "Env frames per decision in `standard` evaluation episodes (`None`: `action_repeat`).\nThe learnt values carry over to a shorter hold: the `kerb` preset trains at 2 frames\nand scores higher deciding every frame (docs/NOTEBOOK.md).",
            "maximum": 16,
            "minimum": 1,
            "type": [
              "integer",
              "null"
            ]
          },
          "eval_episodes": {
            "description": "Episodes per evaluation.",
            "maximum": 10000,
            "minimum": 1,
            "type": "integer"
          },
          "eval_interval": {
            "description": "Evaluate every this many training episodes (0: never).",
            "maximum": 1000000,
            "minimum": 0,
            "type": "integer"
          },
          "eval_rules": {
            "description": "Rules of evaluation episodes.",
            "enum": [
              "seed-test",
              "standard"
            ],
            "type": "string"
          },
          "eval_seed": {
            "description": "Track seed of the first evaluation episode; episode i uses `eval_seed + i`.",
            "maximum": 18446744073709551615,
            "minimum": 0,
            "type": "integer"
          },
          "exploration_decay": {
            "description": "Per-training-step factor of the multiplicative schedule.",
            "maximum": 1.0,
            "minimum": 0.0,
            "type": "number"
          },
          "exploration_final_eps": {
            "description": "Final ε (`exploration_final_eps`). Above the initial value the linear schedule raises\nε to it; the multiplicative one only lowers ε, so ε then stays at the initial value.",
            "maximum": 1.0,
            "minimum": 0.0,
            "type": "number"
          },
          "exploration_initial_eps": {
            "description": "Starting ε (`exploration_initial_eps`).",
            "maximum": 1.0,
            "minimum": 0.0,
            "type": "number"
          },
          "exploration_schedule": {
            "description": "ε schedule shape.",
            "oneOf": [
              {
                "const": "multiplicative",
                "description": "ε ← ε·`exploration_decay` after every training step while above the final value (seed).",
                "type": "string"
              },
              {
                "const": "linear",
                "description": "Linear from the initial to the final value over `exploration_steps` decisions.",
                "type": "string"
              }
            ]
          },
          "exploration_steps": {
            "description": "Decisions over which the linear schedule reaches its final value.",
            "maximum": 1000000000,
            "minimum": 1,
            "type": "integer"
          },
          "frame_stack": {
            "description": "Frames stacked as channels (1 = no stacking).",
            "maximum": 8,
            "minimum": 1,
            "type": "integer"
          },
          "gamma": {
            "description": "Discount factor (`gamma`).",
            "maximum": 1.0,
            "minimum": 0.0,
            "type": "number"
          },
          "gray_crop": {
            "description": "For `gray`: crop to the top 84 rows.",
            "type": "boolean"
          },
          "ignore_env_termination": {
            "description": "Ignore the env's own termination in training, as the seed code's `done` bug did.",
            "type": "boolean"
          },
          "lap_rule": {
            "description": "Lap completion rule of the env.",
            "oneOf": [
              {
                "const": "reference",
                "description": "The reference behaviour (spec §5.6): the lap check never fires, so an episode ends\nonly when every tile is visited.",
                "type": "string"
              },
              {
                "const": "fixed",
                "description": "The fixed rule (Gymnasium PR #1670): touching tile 0 with more than\n`lap_complete_percent` of the tiles visited finishes the lap.",
                "type": "string"
              }
            ]
          },
          "learning_rate": {
            "description": "Adam learning rate (`learning_rate`); the starting rate when it decays.",
            "maximum": 1.0,
            "minimum": 1e-8,
            "type": "number"
          },
          "learning_rate_decay_start": {
            "default": 0,
            "description": "Gradient steps the rate holds at `learning_rate` before its decay begins (0, the\ndefault: from the first step; optax's `transition_begin`), so a run can keep its\nstarting rate through the learning and lower it late only.",
            "maximum": 1000000000,
            "minimum": 0,
            "type": "integer"
          },
          "learning_rate_decay_steps": {
            "default": 0,
            "description": "Gradient steps over which the rate decays to `learning_rate_final` (0: the final rate\nfrom the first step).",
            "maximum": 1000000000,
            "minimum": 0,
            "type": "integer"
          },
          "learning_rate_final": {
            "default": null,
            "description": "Rate reached by a linear decay over `learning_rate_decay_steps` gradient steps (from\n`learning_rate_decay_start`) and kept after (SB3's `learning_rate` schedule, linear);\nnone for a constant rate.",
            "maximum": 1.0,
            "minimum": 1e-10,
            "type": [
              "number",
              "null"
            ]
          },
          "learning_starts": {
            "description": "Updates begin once the buffer holds more than this many transitions (`learning_starts`).",
            "maximum": 2000000,
            "minimum": 0,
            "type": "integer"
          },
          "loss_reduction": {
            "description": "Huber loss reduction.",
            "oneOf": [
              {
                "const": "taken-action",
                "description": "Standard DQN: the loss of the taken action only, averaged over the batch.",
                "type": "string"
              },
              {
                "const": "all-outputs",
                "description": "The seed code's Keras `fit` on a full target vector: averaged over all 12 outputs, of\nwhich 11 have zero error (the taken action's gradient is scaled by 1/12).",
                "type": "string"
              }
            ]
          },
          "max_episode_steps": {
            "description": "Env step limit (`None`: none, as the seed code's unwrapped env).",
            "maximum": 1000000,
            "minimum": 1,
            "type": [
              "integer",
              "null"
            ]
          },
          "max_grad_norm": {
            "description": "Global gradient-norm clip (`max_grad_norm`); none if absent.",
            "maximum": 1000000.0,
            "minimum": 1e-6,
            "type": [
              "number",
              "null"
            ]
          },
          "n_step": {
            "description": "Multi-step return length (1 = one-step TD).",
            "maximum": 20,
            "minimum": 1,
            "type": "integer"
          },
          "policy": {
            "default": "best",
            "description": "The checkpoints a finished run plays, chosen from its validations: `final` (the last),\n`best` (the highest validation mean), `top-K` (the K highest, greedy on the mean of\ntheir Q-values) or `distil-K` (one network taught by those K after training); a\n`top-K` or `distil-K` run keeps a periodic checkpoint at every validation.",
            "pattern": "^(final|best|(top|distil)-([2-9]|1[0-6]))$",
            "type": "string"
          },
          "preprocess": {
            "description": "Frame preprocessing mode.",
            "enum": [
              "seed",
              "paper",
              "gray"
            ],
            "type": "string"
          },
          "replay_sampling": {
            "description": "Replay sampling scheme.",
            "oneOf": [
              {
                "const": "uniform",
                "description": "Uniform with replacement.",
                "type": "string"
              },
              {
                "const": "recency-weighted",
                "description": "The seed code's: without replacement, probability proportional to recency rank.",
                "type": "string"
              }
            ]
          },
          "skipped_tile_penalty": {
            "default": 0.0,
            "description": "Reward taken off a training decision for each tile the car passed without touching it\n(0: none; evaluations never shape). Such a lap never finishes, so under `standard` rules\na skipped tile costs the frames up to the step limit (tens of points), while the training\nreward alone sees one tile's reward, and no discounted value can link the two.",
            "maximum": 1000.0,
            "minimum": 0.0,
            "type": "number"
          },
          "target_init": {
            "description": "Target network initialisation.",
            "oneOf": [
              {
                "const": "copy",
                "description": "A copy of the online network.",
                "type": "string"
              },
              {
                "const": "random",
                "description": "Its own random weights until the first sync (the seed code's `clone_model`).",
                "type": "string"
              }
            ]
          },
          "target_update_interval": {
            "description": "Target sync period (`target_update_interval`), in `target_update_unit`s.",
            "maximum": 10000000,
            "minimum": 1,
            "type": "integer"
          },
          "target_update_tau": {
            "default": 1.0,
            "description": "How far each target sync moves the target toward the online network\n(`target_update_tau`): 1 (the default, and the seed code) copies it; below 1 is a\nPolyak average, target ← target + τ·(online − target).",
            "maximum": 1.0,
            "minimum": 1e-6,
            "type": "number"
          },
          "target_update_unit": {
            "description": "Unit of the target sync period.",
            "oneOf": [
              {
                "const": "episodes",
                "description": "Sync at the end of every episode whose index is a multiple of the interval (seed).",
                "type": "string"
              },
              {
                "const": "steps",
                "description": "Sync every `target_update_interval` gradient steps.",
                "type": "string"
              }
            ]
          },
          "train_frequency": {
            "description": "Decisions between gradient steps (`train_frequency`).",
            "maximum": 10000,
            "minimum": 1,
            "type": "integer"
          },
          "train_rules": {
            "description": "Rules of training episodes.",
            "enum": [
              "seed-train",
              "seed-test",
              "standard",
              "kerb-train",
              "kerb-train-terminal"
            ],
            "type": "string"
          },
          "update_shards": {
            "default": 1,
            "description": "Parts the batch of a gradient step is split into: each part's gradient is computed on\nits own (up to one thread each) and the parts are summed in order. The arithmetic\ndepends on this number alone, never on how many threads run it, so a run gives the same\nbits on one core or many. 1 (the default, and the seed code's arithmetic): the whole\nbatch in one pass.",
            "maximum": 8,
            "minimum": 1,
            "type": "integer"
          }
        },
        "type": "object"
      }
    Status:
      type: object
      properties: { status: { type: string } }
    Error:
      type: object
      required: [error]
      properties:
        error:
          type: object
          required: [code, message]
          properties:
            code:
              type: string
              description: Stable code.
              enum: [malformed_json, unsupported_media_type, payload_too_large, invalid_body, unknown_field, invalid_field,
                     unknown_hyperparameter, invalid_hyperparameter, invalid_query, not_found, method_not_allowed,
                     invalid_state, submission_conflict, checkpoint_unavailable, policy_unavailable, unauthorized, request_timeout,
                     not_ready, internal, invalid_path, uri_too_long, http_error]
            message: { type: string }
            field: { type: string, description: The request field at fault. }
    JobStatus: { type: string, enum: [queued, running, succeeded, failed, cancelled] }
    ExperimentStatus: { type: string, enum: [running, succeeded, failed, cancelled] }
    ExperimentName: { type: string, pattern: "^[A-Za-z0-9_-]{1,64}$" }
    ExperimentSpec:
      type: object
      additionalProperties: false
      required: [name, seeds]
      description: >-
        What `kerb experiment run` reads from a TOML file, as JSON. Rules that JSON Schema
        cannot state are the server's, each a 422 `invalid_field` naming the field: a spec of
        its own has arms, an extension none (nor `episodes`, `evaluation` or
        `extended_seeds`); arm names are unique; the decision names two different arms and a
        track set the evaluation plays; each track set is listed once; an extension's seeds
        are new; at most 64 seeds and 256 runs (arms × seeds) with the seeds extended.
      properties:
        name: { $ref: "#/components/schemas/ExperimentName" }
        extends:
          type: string
          minLength: 1
          description: >-
            The id of an earlier experiment this one adds seeds to. The extension trains only
            its own seeds, with the earlier experiment's arms, episodes and evaluation, takes
            its decision unless it writes one, and reports every seed of both (the stored spec
            lists the earlier seeds as `extended_seeds`).
        extended_seeds:
          type: array
          items: { type: integer, minimum: 0, maximum: 18446744073709551615 }
          description: Filled in by the server for an extension (the seeds of the experiments it extends); never given.
        seeds:
          type: array
          minItems: 1
          maxItems: 64
          uniqueItems: true
          items: { type: integer, minimum: 0, maximum: 18446744073709551615 }
          description: Run seeds; every arm trains on each (an extension's, the seeds it adds).
        episodes: { type: integer, minimum: 1, maximum: 1000000, description: Training episodes of every run (overrides each arm's preset). }
        arms:
          type: array
          minItems: 1
          maxItems: 16
          description: The arms, the first the baseline every other is compared with.
          items:
            type: object
            additionalProperties: false
            required: [name, preset]
            properties:
              name: { $ref: "#/components/schemas/ExperimentName" }
              preset: { type: string, enum: [seed, paper, kerb] }
              set: { $ref: "#/components/schemas/Hyperparameters" }
        evaluation:
          type: object
          additionalProperties: false
          description: "How each run's policy is played; default: the heldout (200) and test (100) tracks under standard rules."
          properties:
            tracks:
              type: array
              minItems: 1
              maxItems: 3
              items:
                type: object
                additionalProperties: false
                required: [set]
                properties:
                  set: { type: string, enum: [test, validation, heldout] }
                  episodes: { type: integer, minimum: 1, maximum: 10000, description: "Tracks from the set's first; default the set's count." }
            rules: { type: string, enum: [seed-test, standard], default: standard }
        decision:
          type: object
          additionalProperties: false
          required: [adopt, over]
          description: Adopt arm `adopt` over arm `over` if `statistic` of their paired differences (adopt − over) on `tracks` is above `above`.
          properties:
            adopt: { $ref: "#/components/schemas/ExperimentName" }
            over: { $ref: "#/components/schemas/ExperimentName" }
            tracks: { type: string, enum: [test, validation, heldout], default: heldout }
            statistic: { type: string, enum: [mean-difference, interval-low], default: mean-difference }
            above: { type: number, default: 0 }
    Experiment:
      type: object
      required: [id, name, status, created_at, spec, runs, summary]
      properties:
        id: { type: string }
        name: { type: string }
        status: { $ref: "#/components/schemas/ExperimentStatus" }
        created_at: { type: string }
        spec: { type: object, description: The spec as stored. }
        runs:
          type: array
          description: Each arm's seed, in the spec's order (seeds, then arms).
          items:
            type: object
            required: [arm, seed, trained_by, training, policy, evaluations]
            properties:
              arm: { type: string }
              seed: { type: integer }
              trained_by: { type: [string, "null"], description: The arm whose training job it shares. }
              training: { oneOf: [{ type: "null" }, { type: object, required: [id, status], properties: { id: { type: string }, status: { $ref: "#/components/schemas/JobStatus" } } }] }
              policy: { oneOf: [{ type: "null" }, { $ref: "#/components/schemas/Policy" }] }
              evaluations: { type: object, description: "Per track set, its eval job ({id, status}) once made, else null." }
        summary:
          type: object
          description: "summary.json of `kerb experiment run`: per arm its runs and statistics, the paired comparisons, the verdict."
          required: [name, runs_done, runs_total, statistics, arms, comparisons, verdict]
    Submission:
      description: A training or an evaluation job, told apart by `kind`.
      oneOf:
        - $ref: "#/components/schemas/TrainSubmission"
        - $ref: "#/components/schemas/EvalSubmission"
      discriminator:
        propertyName: kind
        mapping:
          train: "#/components/schemas/TrainSubmission"
          eval: "#/components/schemas/EvalSubmission"
    TrainSubmission:
      type: object
      additionalProperties: false
      required: [kind]
      # The episode budget once: at the top level or in `hyperparameters`, not both.
      not:
        required: [episodes, hyperparameters]
        properties:
          hyperparameters: { required: [episodes] }
      properties:
        kind: { type: string, const: train }
        preset:
          type: string
          enum: [seed, paper, kerb]
          default: seed
          description: >-
            The starting hyperparameter set; `seed` (the seed code's settings, as
            `kerb train` defaults to) when omitted.
        seed: { type: integer, minimum: 0, maximum: 18446744073709551615, default: 0, description: Run seed. }
        episodes:
          type: integer
          minimum: 1
          maximum: 1000000
          description: Training episodes; overrides the preset. Not together with `hyperparameters.episodes`.
        hyperparameters:
          $ref: "#/components/schemas/Hyperparameters"
          description: >-
            Overrides by key of the preset's hyperparameters; an unknown key or a value out of
            range is a 422 naming it. Every combination of values in range is a valid run (the
            largest batch fits the smallest buffer), so there are no rules between keys.
        submission_id: { $ref: "#/components/schemas/SubmissionId" }
        priority: { $ref: "#/components/schemas/Priority" }
    EvalSubmission:
      type: object
      additionalProperties: false
      required: [kind]
      # What to play: a checkpoint (with an optional ensemble), or a train job's policy.
      oneOf:
        - { required: [checkpoint] }
        - { required: [policy], not: { anyOf: [{ required: [checkpoint] }, { required: [ensemble] }] } }
      # The first track once: a seed or a named track set, not both.
      not: { required: [seed, tracks] }
      properties:
        kind: { type: string, const: eval }
        policy:
          type: object
          additionalProperties: false
          required: [job_id]
          properties:
            job_id: { type: string }
          description: >-
            A succeeded train job whose policy to play (its `policy` rule's checkpoints, as the
            job view shows them): the job must exist (else 404 not_found, field `policy.job_id`)
            and have succeeded as a train job (else 409 policy_unavailable).
        tracks:
          type: string
          enum: [test, validation, heldout]
          description: >-
            Named tracks: `test` (100 from 1000000), `validation` (200 from 2000000) or
            `heldout` (200 from 2000300); sets the first track and the default episode count.
        checkpoint:
          $ref: "#/components/schemas/CheckpointReference"
          description: The training job's checkpoint to evaluate; the job must exist (else 404 not_found) and have it (else 409 checkpoint_unavailable).
        ensemble:
          type: array
          maxItems: 15
          items: { $ref: "#/components/schemas/CheckpointReference" }
          description: >-
            Further checkpoints played with `checkpoint` as an ensemble, greedy on the mean of
            their Q-values (`kerb eval --ensemble`); each is checked and copied as `checkpoint`
            is, its errors naming `ensemble[i].job_id` or `ensemble[i].which`. Members must read
            states alike (preprocessing and frame stack), else the job fails when it starts.
        seed: { type: integer, minimum: 0, maximum: 18446744073709551615, default: 1000000, description: Track seed of the first episode (the test tracks start at 1000000). }
        episodes: { type: integer, minimum: 1, maximum: 100000, default: 10, description: Episodes; default the `tracks` set's count, else 10. }
        rules: { type: string, enum: [seed-test, standard], default: standard }
        record: { type: boolean, default: false, description: Keep the first episode as a GIF. }
        hyperparameters:
          type: object
          additionalProperties: false
          properties:
            max_episode_steps: { type: integer, minimum: 1, maximum: 4294967295 }
            action_repeat:
              type: integer
              minimum: 1
              maximum: 16
              description: Env frames per decision; default the checkpoint's eval_action_repeat, else its action_repeat.
            domain_randomize: { type: boolean, default: false, description: "Play Gymnasium's domain-randomised colours (drawn at each episode's reset, before its track, so the tracks are other than the plain seeds')." }
        submission_id: { $ref: "#/components/schemas/SubmissionId" }
        priority: { $ref: "#/components/schemas/Priority" }
    CheckpointReference:
      type: object
      description: A training job's checkpoint, by slot or by the episode it was written after (`distilled` is the student a `distil-K` job taught after training, which no episode number names).
      additionalProperties: false
      required: [job_id, which]
      properties:
        job_id: { type: string }
        which: { oneOf: [{ type: string, enum: [latest, best, distilled] }, { type: integer, minimum: 0, maximum: 18446744073709551615 }] }
    SubmissionId: { type: string, minLength: 1, maxLength: 128, description: Idempotency key (characters, not bytes). }
    Priority: { type: integer, minimum: -1000, maximum: 1000, default: 0, description: Higher runs first. }
    Job:
      type: object
      properties:
        id: { type: string }
        kind: { type: string, enum: [train, eval] }
        status: { $ref: "#/components/schemas/JobStatus" }
        priority: { type: integer }
        seed: { type: integer }
        submission_id: { type: [string, "null"] }
        request: { type: object, description: The submitted body. }
        hyperparameters: { type: [object, "null"], description: Resolved hyperparameters (train). }
        evaluation: { type: [object, "null"], description: Resolved settings (eval). }
        progress:
          type: object
          properties:
            episodes_done: { type: integer }
            episodes_total: { type: integer }
            steps: { type: integer }
            steps_per_second: { type: [number, "null"] }
            eta_seconds: { type: [number, "null"] }
        policy:
          description: What a succeeded train job plays (null for any other job).
          oneOf:
            - { type: "null" }
            - $ref: "#/components/schemas/Policy"
        latest_return: { type: [number, "null"] }
        best_return: { type: [number, "null"] }
        attempts: { type: integer }
        cancel_requested: { type: boolean }
        lease:
          type: object
          properties:
            owner: { type: [string, "null"] }
            expires_at: { type: [string, "null"] }
            heartbeat_at: { type: [string, "null"] }
        error: { type: [string, "null"] }
        created_at: { type: string }
        updated_at: { type: string }
        queued_at: { type: string }
        started_at: { type: [string, "null"] }
        finished_at: { type: [string, "null"] }
    Policy:
      type: object
      description: A finished run's policy, chosen from its validations by its `policy` hyperparameter (for `distil-K`, the one network its job taught from its top K after training).
      required: [rule, members]
      properties:
        rule: { type: string, description: "final, best, top-K or distil-K" }
        members:
          type: array
          minItems: 1
          description: The checkpoints it plays, highest validation mean first (an ensemble when several).
          items:
            type: object
            required: [episode, checkpoint, validation_mean]
            properties:
              episode: { type: integer, description: Training episodes behind the checkpoint. }
              checkpoint: { type: string, description: "Its slot: best, latest, episode_N, or distil-K-N (the distilled checkpoint)." }
              validation_mean: { type: [number, "null"] }
        teachers:
          type: array
          description: For `distil-K`, the checkpoints that taught its member, highest validation mean first (absent for other rules).
          items:
            type: object
            required: [episode, checkpoint, validation_mean]
            properties:
              episode: { type: integer }
              checkpoint: { type: string }
              validation_mean: { type: [number, "null"] }
    EpisodeRecord:
      type: object
      properties:
        episode: { type: integer }
        seed: { type: integer }
        steps: { type: integer }
        decisions: { type: integer }
        episodic_return: { type: number }
        clipped_return: { type: [number, "null"] }
        tiles_visited: { type: integer }
        total_tiles: { type: integer }
        exploration_rate: { type: number }
        td_loss: { type: [number, "null"] }
        q_values: { type: [number, "null"] }
        global_step: { type: integer }
        wall_time_s: { type: number }
        end_reason: { type: string }
    ReturnSummary:
      type: object
      properties:
        count: { type: integer }
        max: { type: number }
        min: { type: number }
        mean: { type: number }
        std: { type: number }
        variance: { type: number }
    Checkpoint:
      type: object
      properties:
        id: { type: string }
        job_id: { type: string }
        kind: { type: string, enum: [latest, periodic, best, distilled] }
        episode: { type: integer }
        global_step: { type: integer }
        size_bytes: { type: integer }
        eval_mean_return: { type: [number, "null"] }
        created_at: { type: string }
        download: { type: string }
