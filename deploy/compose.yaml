# kerb as a fleet on one host: PostgreSQL for job state, MinIO (S3-compatible) for artifacts,
# the API (no workers of its own) and three workers. From the repository root:
#
#   docker compose -f deploy/compose.yaml up --build --scale worker=3
#   curl -H "Authorization: Bearer change-me" localhost:8080/v1/jobs
#
# Every kerb process reads the same environment (x-kerb): one database, one bucket. The workers
# keep only working copies in their own /data; whatever a job needs to resume elsewhere is in
# the bucket. Set KERB_TOKEN (and the passwords) in the environment or an .env file.
name: kerb

x-kerb: &kerb
  image: kerb:latest
  environment: &kerb-env
    KERB_DATABASE_URL: postgres://kerb:${POSTGRES_PASSWORD:-kerb}@postgres:5432/kerb
    KERB_ARTIFACTS: s3://kerb/artifacts
    KERB_TOKEN: ${KERB_TOKEN:-change-me}
    AWS_ACCESS_KEY_ID: kerb
    AWS_SECRET_ACCESS_KEY: ${MINIO_PASSWORD:-kerb-secret}
    AWS_REGION: us-east-1
    AWS_ENDPOINT_URL: http://minio:9000
    AWS_ALLOW_HTTP: "true"
  depends_on:
    postgres: { condition: service_healthy }
    bucket: { condition: service_completed_successfully }
  restart: unless-stopped

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: kerb
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-kerb}
      POSTGRES_DB: kerb
    volumes: [postgres:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "kerb", "-d", "kerb"]
      interval: 5s
      retries: 20

  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: kerb
      MINIO_ROOT_PASSWORD: ${MINIO_PASSWORD:-kerb-secret}
    volumes: [minio:/data]
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      retries: 20

  # Makes the bucket once, then exits.
  bucket:
    image: minio/mc:RELEASE.2025-04-16T18-13-26Z
    depends_on:
      minio: { condition: service_healthy }
    entrypoint:
      - sh
      - -c
      - mc alias set s3 http://minio:9000 kerb "$${MINIO_PASSWORD}" && mc mb --ignore-existing s3/kerb
    environment:
      MINIO_PASSWORD: ${MINIO_PASSWORD:-kerb-secret}

  api:
    <<: *kerb
    build: { context: .., dockerfile: Dockerfile }
    command: ["serve", "--workers", "0"]
    ports: ["8080:8080"]
    # SIGTERM drains: open streams end, requests finish.
    stop_grace_period: 30s

  worker:
    <<: *kerb
    command: ["worker"]
    environment:
      <<: *kerb-env
      KERB_HEALTH_BIND: 0.0.0.0:8081
    # `mode` is compose's default; podman-compose scales only when it is said.
    deploy: { mode: replicated, replicas: 3 }
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8081/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
    # SIGTERM stops each job at its next step and hands it back to the queue; another
    # worker resumes it from its last episode boundary. An episode's evaluation can take a
    # while, so allow a minute.
    stop_grace_period: 60s

volumes:
  postgres:
  minio:
