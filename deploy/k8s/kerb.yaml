# kerb on Kubernetes: the API (Deployment + Service) and a worker Deployment, against a
# PostgreSQL database and an S3 bucket you already run (a managed service, or the charts of
# your choice); kerb creates its tables itself. Fill in the Secret, then:
#
#   kubectl apply -f deploy/k8s/kerb.yaml
#   kubectl scale deployment/kerb-worker --replicas=8
#
# The image is the repository's Dockerfile (docker build -t <registry>/kerb:<tag> .).
apiVersion: v1
kind: Secret
metadata:
  name: kerb
type: Opaque
stringData:
  KERB_TOKEN: change-me
  KERB_DATABASE_URL: postgres://kerb:change-me@postgres.example.internal:5432/kerb
  AWS_ACCESS_KEY_ID: change-me
  AWS_SECRET_ACCESS_KEY: change-me
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: kerb
data:
  KERB_ARTIFACTS: s3://kerb-artifacts/prod
  AWS_REGION: eu-west-1
  # For an S3-compatible server instead of AWS:
  # AWS_ENDPOINT_URL: http://minio.storage.svc:9000
  # AWS_ALLOW_HTTP: "true"
  RUST_LOG: info,tower_http=info,sqlx=warn
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: kerb-api
  labels: { app.kubernetes.io/name: kerb, app.kubernetes.io/component: api }
spec:
  # The API keeps no state of its own: run as many as the load asks.
  replicas: 2
  selector:
    matchLabels: { app.kubernetes.io/name: kerb, app.kubernetes.io/component: api }
  template:
    metadata:
      labels: { app.kubernetes.io/name: kerb, app.kubernetes.io/component: api }
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: { runAsNonRoot: true, runAsUser: 10001 }
      containers:
        - name: api
          image: ghcr.io/example/kerb:0.1.0
          args: ["serve", "--workers", "0"]
          ports: [{ name: http, containerPort: 8080 }]
          envFrom:
            - secretRef: { name: kerb }
            - configMapRef: { name: kerb }
          env:
            - { name: KERB_BIND, value: "0.0.0.0:8080" }
          livenessProbe:
            httpGet: { path: /healthz, port: http }
            periodSeconds: 10
          readinessProbe:
            # 503 while the database is out of reach: taken out of the Service meanwhile.
            httpGet: { path: /readyz, port: http }
            periodSeconds: 5
          resources:
            requests: { cpu: 250m, memory: 256Mi }
          volumeMounts: [{ name: data, mountPath: /data }]
      volumes:
        - { name: data, emptyDir: {} }
---
apiVersion: v1
kind: Service
metadata:
  name: kerb
spec:
  selector: { app.kubernetes.io/name: kerb, app.kubernetes.io/component: api }
  ports: [{ name: http, port: 80, targetPort: http }]
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: kerb-worker
  labels: { app.kubernetes.io/name: kerb, app.kubernetes.io/component: worker }
spec:
  replicas: 3
  selector:
    matchLabels: { app.kubernetes.io/name: kerb, app.kubernetes.io/component: worker }
  template:
    metadata:
      labels: { app.kubernetes.io/name: kerb, app.kubernetes.io/component: worker }
    spec:
      # SIGTERM stops each job at its next step and hands it back to the queue (another
      # worker resumes it from its last episode boundary, exactly); an in-training evaluation
      # can take a minute, so the grace period allows two.
      terminationGracePeriodSeconds: 120
      securityContext: { runAsNonRoot: true, runAsUser: 10001 }
      containers:
        - name: worker
          image: ghcr.io/example/kerb:0.1.0
          args: ["worker"]
          ports: [{ name: health, containerPort: 8081 }]
          envFrom:
            - secretRef: { name: kerb }
            - configMapRef: { name: kerb }
          env:
            - { name: KERB_HEALTH_BIND, value: "0.0.0.0:8081" }
            # One training job per worker: each keeps one core busy.
            - { name: KERB_WORKERS, value: "1" }
          livenessProbe:
            httpGet: { path: /healthz, port: health }
            periodSeconds: 10
          readinessProbe:
            httpGet: { path: /readyz, port: health }
            periodSeconds: 10
          resources:
            # A kerb-preset run holds its replay buffer (about 0.5 GB) in memory.
            requests: { cpu: "1", memory: 1Gi }
            limits: { memory: 2Gi }
          volumeMounts: [{ name: data, mountPath: /data }]
      volumes:
        # Working copies only: what a job needs to resume elsewhere is in the bucket.
        - { name: data, emptyDir: {} }
