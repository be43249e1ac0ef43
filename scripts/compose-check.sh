#!/usr/bin/env bash
# Runs deploy/compose.yaml for real, under podman-compose (PyPI, pinned, installed into
# target/compose-venv on first use), with deploy/compose.podman.yaml standing in for the two
# registry images: PostgreSQL, the S3 server and its bucket, the API and three workers. A
# training job goes through the API, runs on a worker, and its checkpoint comes back through
# the API from the bucket; every container's health check passes; then it all comes down,
# volumes too. Takes the kerb binary to put in the image (default target/release/kerb).
#
# podman 4.3 (Debian 12) cannot wait for a health check, and cannot start a container that
# requires one that has exited (the bucket): so the backing services start first, and the
# kerb services once those are ready, with --no-deps. Their dependencies stay in compose.yaml
# for engines that honour them.
set -euo pipefail
cd "$(dirname "$0")/.."
binary=${1:-${CARGO_TARGET_DIR:-target}/release/kerb}
venv=${CARGO_TARGET_DIR:-target}/compose-venv
version=1.6.0
if ! "$venv/bin/podman-compose" --version 2>/dev/null | grep -q "podman-compose version $version"; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "podman-compose==$version"
fi
start=$SECONDS
scripts/container.sh build --binary "$binary" --tag kerb:latest >/dev/null
scripts/container.sh postgres >/dev/null
scripts/container.sh moto >/dev/null

compose=("$venv/bin/podman-compose" -f deploy/compose.yaml -f deploy/compose.podman.yaml)
token=change-me
api=http://127.0.0.1:8080
if curl -s -o /dev/null "$api/healthz"; then
  echo "FATAL: something already answers on $api (compose.yaml publishes the API there)" >&2
  exit 1
fi
# Whatever happens, the fleet comes down, with its named and anonymous volumes.
down() {
  local volumes
  volumes="$(podman ps -a --filter label=io.podman.compose.project=kerb -q \
    | xargs -r podman inspect --format '{{range .Mounts}}{{.Name}} {{end}}')"
  "${compose[@]}" down -v -t 10 >/dev/null 2>&1 || true
  # shellcheck disable=SC2086 # one name a word
  [ -z "${volumes// /}" ] || podman volume rm -f $volumes >/dev/null 2>&1 || true
}
trap down EXIT
down

"${compose[@]}" up -d postgres minio bucket >/dev/null 2>&1
[ "$(podman wait kerb_bucket_1)" = 0 ] || { podman logs kerb_bucket_1 >&2; exit 1; }
for _ in $(seq 1 60); do
  podman exec kerb_postgres_1 pg_isready -q -U kerb -d kerb && break
  sleep 1
done
"${compose[@]}" up -d --no-deps api worker >/dev/null 2>&1
for _ in $(seq 1 60); do
  [ "$(curl -s -o /dev/null -w '%{http_code}' "$api/readyz")" = 200 ] && break
  sleep 1
done

# Each worker reaches the S3 server before a job is sent. Without this step 3 runs of 6 here
# failed, the job's first uploads from a worker that had just started timing out for 20 s
# (object_store's 3 retries); with it, 8 of 8 passed, and in one of them a worker reached the
# server only at its 16th try: a just-started container on podman 4.3's bridge can be cut
# off from the others for some seconds. kerb's own wait-and-retry through an S3 outage is
# another matter (issue 37).
for worker in kerb_worker_1 kerb_worker_2 kerb_worker_3; do
  for attempt in $(seq 1 60); do
    if podman exec "$worker" curl -s -o /dev/null --max-time 2 http://minio:9000/; then
      [ "$attempt" = 1 ] || echo "compose-check: $worker reached the S3 server at try $attempt"
      break
    fi
    [ "$attempt" = 60 ] && { echo "FATAL: $worker cannot reach the S3 server" >&2; exit 1; }
    sleep 1
  done
done

auth=(-H "Authorization: Bearer $token")
job="$(curl -fsS "${auth[@]}" -H 'content-type: application/json' "$api/v1/jobs" -d '{
  "kind": "train", "preset": "seed", "seed": 0, "episodes": 20,
  "hyperparameters": {"max_episode_steps": 150, "batch_size": 4, "buffer_size": 512, "learning_starts": 8}}' \
  | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')"
status=""
for _ in $(seq 1 120); do
  status="$(curl -fsS "${auth[@]}" "$api/v1/jobs/$job" | python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])')"
  case "$status" in succeeded | failed | cancelled) break ;; esac
  sleep 1
done
[ "$status" = succeeded ] || { echo "FATAL: job $job is $status" >&2; podman logs kerb_worker_1 >&2; exit 1; }
episodes="$(curl -fsS "${auth[@]}" "$api/v1/jobs/$job/episodes?format=csv" | tail -n +2 | wc -l)"
[ "$episodes" = 20 ] || { echo "FATAL: $episodes episodes stored, not 20" >&2; exit 1; }
# The checkpoint, written by a worker to the bucket, served by the API (which has no copy).
download="$(curl -fsS "${auth[@]}" "$api/v1/jobs/$job/checkpoints" | python3 -c '
import json, sys
print(next(c["download"] for c in json.load(sys.stdin)["checkpoints"] if c["kind"] == "latest"))')"
bytes="$(curl -fsS "${auth[@]}" "$api$download" | wc -c)"
[ "$bytes" -gt 0 ] || { echo "FATAL: an empty checkpoint" >&2; exit 1; }
# Which worker ran it, and every kerb container's own HEALTHCHECK.
owner="$(podman ps --filter label=io.podman.compose.service=worker --format '{{.Names}}' \
  | while read -r worker; do
      if podman logs "$worker" 2>&1 | grep -q "job=$job"; then echo "$worker"; fi
    done)"
for container in kerb_postgres_1 kerb_minio_1 kerb_api_1 kerb_worker_1 kerb_worker_2 kerb_worker_3; do
  podman healthcheck run "$container" >/dev/null || { echo "FATAL: $container unhealthy" >&2; exit 1; }
done
workers="$(podman ps --filter label=io.podman.compose.service=worker -q | wc -l)"
[ "$workers" = 3 ] || { echo "FATAL: $workers workers, not 3" >&2; exit 1; }
echo "compose-check: job $job ran on ${owner:-?}: $episodes episodes, a $bytes-byte checkpoint" \
  "through the bucket; $workers workers, every health check passing; $((SECONDS - start)) s"
