#!/usr/bin/env bash
# The nearest thing to applying deploy/k8s/kerb.yaml that runs here: `podman kube play` of a
# copy adapted to this machine, then a training job through its API. No Kubernetes API server
# is packaged by Debian or by the registries these machines reach, so no cluster runs it; podman
# runs the manifest's Deployments as pods instead (image, args, envFrom, env, securityContext,
# probes as health checks, the data volume). The adaptations, each for a reason of this machine:
# - the Secret's keys move into the ConfigMap: podman 4.3 stores a kube Secret in a form its own
#   envFrom then fails to read ("secret kerb is not valid JSON");
# - the database and the S3 endpoint are the machine's PostgreSQL (a scratch database) and a
#   moto server (scripts/moto.sh) on loopback, so the pods share the host's network: then
#   containerPort mappings are refused, the probes name their ports by number, and one replica
#   of each Deployment runs (two on one host network would want the same port).
# Takes the kerb binary to put in the image (default target/release/kerb).
set -euo pipefail
cd "$(dirname "$0")/.."
binary=${1:-${CARGO_TARGET_DIR:-target}/release/kerb}
work="$(mktemp -d /var/tmp/kerb-kube.XXXXXX)"
database=kerb_kube_play_$$
port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
postgres="$(scripts/postgres.sh)"
moto_pid=""
cleanup() {
  podman kube down "$work/kerb.yaml" >/dev/null 2>&1 || true
  # podman makes the manifest's emptyDir `data` a named volume of that name.
  podman volume rm -f data >/dev/null 2>&1 || true
  [ -z "$moto_pid" ] || kill "$moto_pid" 2>/dev/null || true
  psql "$postgres" -qc "DROP DATABASE IF EXISTS $database WITH (FORCE)" >/dev/null 2>&1 || true
  podman rmi ghcr.io/example/kerb:0.1.0 >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT

tag="$(scripts/container.sh build --binary "$binary" --tag kerb:latest)"
# The image the manifest names, here the one just built.
image="$(sed -n 's/^ *image: //p' deploy/k8s/kerb.yaml | sort -u)"
podman tag "$tag" "$image"
"$(scripts/moto.sh)" -H 127.0.0.1 -p "$port" >"$work/moto.log" 2>&1 &
moto_pid=$!
psql "$postgres" -qc "CREATE DATABASE $database"
database_url="$(python3 -c 'import sys, urllib.parse as u; p = u.urlparse(sys.argv[1]); print(p._replace(path="/" + sys.argv[2]).geturl())' "$postgres" "$database")"
bucket="$(sed -n 's#^ *KERB_ARTIFACTS: s3://\([^/]*\).*#\1#p' deploy/k8s/kerb.yaml)"
for _ in $(seq 1 60); do
  curl -fsS -X PUT "http://127.0.0.1:$port/$bucket" >/dev/null 2>&1 && break
  sleep 0.5
done

python3 - deploy/k8s/kerb.yaml "$database_url" "http://127.0.0.1:$port" >"$work/kerb.yaml" <<'EOF'
import re, sys
manifest, database_url, endpoint = sys.argv[1:4]
docs = open(manifest).read().split("\n---\n")
secret = next(d for d in docs if "\nkind: Secret\n" in "\n" + d)
moved = re.findall(r"^  (\w+): (.*)$", secret.split("stringData:\n", 1)[1], re.M)
out = []
for doc in docs:
    if doc is secret:
        continue
    if "\nkind: ConfigMap\n" in "\n" + doc:
        lines = [f"  {k}: {database_url if k == 'KERB_DATABASE_URL' else v}" for k, v in moved]
        doc = doc.replace("\ndata:\n", "\ndata:\n" + "\n".join(lines) + "\n", 1)
        doc = re.sub(r"  # AWS_ENDPOINT_URL: .*", f"  AWS_ENDPOINT_URL: {endpoint}", doc)
        doc = doc.replace('  # AWS_ALLOW_HTTP: "true"', '  AWS_ALLOW_HTTP: "true"')
    doc = doc.replace("            - secretRef: { name: kerb }\n", "")
    doc = re.sub(r"\n *ports: \[\{ name: \w+, containerPort: \d+ \}\]", "", doc)
    doc = doc.replace("port: http }", "port: 8080 }").replace("port: health }", "port: 8081 }")
    doc = re.sub(r"replicas: \d+", "replicas: 1", doc)
    out.append(doc)
print("\n---\n".join(out))
EOF
podman kube play --network host "$work/kerb.yaml" >/dev/null 2>&1 \
  || { podman kube play --network host "$work/kerb.yaml" 2>&1 | grep -v systemd >&2; exit 1; }

api=http://127.0.0.1:8080
auth=(-H "Authorization: Bearer $(sed -n 's/^ *KERB_TOKEN: //p' deploy/k8s/kerb.yaml)")
for _ in $(seq 1 60); do
  [ "$(curl -s -o /dev/null -w '%{http_code}' "$api/readyz")" = 200 ] && break
  sleep 0.5
done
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
[ "$status" = succeeded ] || { echo "FATAL: job $job is $status" >&2; exit 1; }
for container in kerb-api-pod-0-api kerb-worker-pod-0-worker; do
  uid="$(podman exec "$container" sh -c 'grep ^Uid: /proc/1/status' | awk '{print $2}')"
  [ "$uid" = 10001 ] || { echo "FATAL: $container runs as uid $uid" >&2; exit 1; }
  # The manifest's livenessProbe, which podman made the container's health check.
  podman healthcheck run "$container" >/dev/null || { echo "FATAL: $container unhealthy" >&2; exit 1; }
done
grep -q "job=$job" <(podman logs kerb-worker-pod-0-worker 2>&1) \
  || { echo "FATAL: the worker pod did not run job $job" >&2; exit 1; }
echo "kube-play: deploy/k8s/kerb.yaml (adapted) under podman kube play: job $job succeeded on" \
  "the worker pod; both pods uid 10001, their liveness probes passing"
