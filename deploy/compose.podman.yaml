# compose.yaml where no image registry can be reached (kerb's development and CI machines),
# under podman-compose. The two images compose.yaml pulls from a registry are replaced by
# images made here, under the same service names, so everything else (the kerb services, their
# environment, the volumes, the order of starting) is compose.yaml's own:
#
#   scripts/container.sh build --binary target/release/kerb --tag kerb:latest
#   scripts/container.sh postgres && scripts/container.sh moto
#   podman-compose -f deploy/compose.yaml -f deploy/compose.podman.yaml up -d
#
# (podman-compose from PyPI; scripts/compose-check.sh runs exactly this, a job through it, and
# takes it down.)
services:
  # PostgreSQL from Debian's package, with the official image's POSTGRES_* variables.
  postgres:
    image: localhost/kerb-postgres:15

  # moto's S3 server in MinIO's place, on MinIO's port: the kerb services' AWS_ENDPOINT_URL
  # (http://minio:9000) is unchanged. It keeps objects in memory, not in the volume.
  minio:
    image: localhost/kerb-moto:5.1.22
    command: ["-H", "0.0.0.0", "-p", "9000"]
    healthcheck:
      # !override: replaced, not appended to compose.yaml's `mc ready` (compose's own tag).
      test: !override ["CMD", "/opt/moto/bin/python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9000/')"]

  # The bucket, made with boto3 (which moto brings) instead of MinIO's mc. It waits for the
  # server itself: podman before 4.6 cannot wait for a health check, so podman-compose starts
  # it as soon as the server's container has started.
  bucket:
    image: localhost/kerb-moto:5.1.22
    entrypoint:
      - /opt/moto/bin/python
      - -c
      - |
        import os, time, boto3
        s3 = boto3.client("s3", endpoint_url="http://minio:9000", region_name="us-east-1",
                          aws_access_key_id="kerb",
                          aws_secret_access_key=os.environ["MINIO_PASSWORD"])
        for attempt in range(60):
            try:
                s3.create_bucket(Bucket="kerb")
                break
            except Exception as error:
                print("waiting for the S3 server:", error, flush=True)
                time.sleep(1)
        else:
            raise SystemExit("the S3 server never answered")
