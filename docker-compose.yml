# VGAIfO-SO on one workstation: Redis (the replay store), a Ray head and scalable Ray workers, one
# training job submitted with `ray job submit`, Prometheus and Grafana.
#
#   cp .env.example .env        # then set REDIS_PASSWORD, RAY_AUTH_TOKEN and GRAFANA_ADMIN_PASSWORD
#   docker compose up --build   # or: docker compose up --scale ray-worker=3
#
# Grafana http://127.0.0.1:3000, Prometheus http://127.0.0.1:9090, Ray dashboard http://127.0.0.1:8265.
# Every published port is bound to 127.0.0.1: nothing here has TLS, and the Ray job API runs any
# command it is sent. Redis and the metrics exporters are not published at all. docs/deployment.md
# has the rest (what each variable does, and going from here to a real cluster). Where Docker Hub
# cannot be reached: deploy/local-images.sh, then add `-f deploy/docker-compose.offline.yml` (README.md).
name: vgaifoso

# Every service: no Linux capabilities, and no gaining privileges later (setuid binaries, file
# capabilities). Each one runs as a non-root user of its image (Redis by `user:` below), which needs
# neither: no chown, no binding ports below 1024, no switching users at start.
x-hardened: &hardened
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]

# Images are pinned by tag. Pin them by digest too (image: name:tag@sha256:...) where your registry
# is reachable: `docker buildx imagetools inspect redis:7.2.7-alpine` prints it.
x-vgaifoso: &vgaifoso
  <<: *hardened
  image: ${VGAIFOSO_IMAGE:-vgaifoso:0.1.0}
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      BASE_IMAGE: ${VGAIFOSO_BASE_IMAGE:-python:3.11-slim-bookworm}
      TORCH_INDEX_URL: ${VGAIFOSO_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
      PACKAGE_INDEX_URL: ${VGAIFOSO_PACKAGE_INDEX_URL:-https://pypi.org/simple}
    # Behind a TLS-intercepting proxy: its CA bundle, trusted by pip and uv while building (the
    # Dockerfile's extra_ca secret, in no layer of the image). The default file is empty: none.
    secrets: [extra_ca]
  # Ray starts many processes under `ray start --block`; an init reaps them and forwards signals.
  init: true

x-ray-node: &ray-node
  <<: *vgaifoso
  # Ray's object store lives in /dev/shm; Docker's default of 64 MB would push it to disk.
  shm_size: ${RAY_SHM_SIZE:-2gb}
  environment: &ray-env
    # Ray 2.61 runs with token authentication: every node, and every client (the trainer), must
    # hold the same token, or the workers cannot join and the job API refuses the submission.
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in .env (see .env.example)}
    # ...except on the metrics endpoint (8080), which Prometheus scrapes without a token: it is
    # reachable on the compose network only, never published.
    RAY_AUTH_SKIP_METRICS: "1"
  restart: unless-stopped

services:
  redis:
    <<: *hardened
    image: redis:7.2.7-alpine
    # The image's entrypoint drops from root to the redis user only when its command is redis-server
    # itself; this one is `sh -c`, so the user is set here. /data is the redis user's in the image, and
    # a new volume takes that owner (a volume written by an older, root Redis: chown it to 999 once).
    user: redis
    # The password comes from the environment (REDIS_PASSWORD below, from .env), expanded by the
    # container's shell when Redis starts (Redis then overwrites its argv with its title, so `ps`
    # shows no password); redis-cli in the healthcheck reads it from REDISCLI_AUTH.
    # noeviction: a full store refuses writes loudly instead of dropping records the learners need.
    # appendfsync always: a record is on disk before Redis acknowledges it (everysec can lose up to
    # 2 s of acknowledged records, even to a crash of Redis alone; see docs/deployment.md).
    command:
      - sh
      - -c
      - >-
        exec redis-server --requirepass "$$REDIS_PASSWORD"
        --appendonly yes --appendfsync always --save ''
        --maxmemory "$$REDIS_MAXMEMORY" --maxmemory-policy noeviction
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}
      REDISCLI_AUTH: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}
      REDIS_MAXMEMORY: ${REDIS_MAXMEMORY:-2gb}
    # Above maxmemory: AOF rewrites fork, and the child's copy-on-write pages count here too.
    mem_limit: ${REDIS_MEM_LIMIT:-3g}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 5s
    restart: unless-stopped

  redis-exporter:
    <<: *hardened
    image: oliver006/redis_exporter:v1.62.0-alpine
    environment:
      REDIS_ADDR: redis://redis:6379
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9121/health"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  ray-head:
    <<: *ray-node
    environment:
      <<: *ray-env
      # The Redis password of the job's --replay URL. The job's driver runs on the head and reads it
      # here: it never travels with the job (its entrypoint and runtime env are argv and logs), and the
      # rollout workers get the store from the driver, so the ray-worker nodes do not hold it.
      VGAIFOSO_REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}
    # GCS on 6380, not Ray's default 6379: that is Redis's port, and one address must not mean both.
    # No CPUs by default: the head runs the job's driver, the learners (num_cpus=0) and Ray's own
    # services, and the rollout workers (1 CPU each) go to the ray-worker containers.
    # The dashboard (and its job API) listens on all of the container's interfaces so that the
    # trainer container can reach it; on the host it is published on 127.0.0.1 only.
    command: >-
      ray start --head --block
      --port=6380
      --dashboard-host=0.0.0.0 --dashboard-port=8265
      --metrics-export-port=8080
      --num-cpus=${RAY_HEAD_NUM_CPUS:-0}
      --object-store-memory=${RAY_OBJECT_STORE_BYTES:-1000000000}
      --disable-usage-stats
    ports:
      - "127.0.0.1:${RAY_DASHBOARD_PORT:-8265}:8265"
    volumes:
      # run folders (VGAIFOSO_OUT) and the demo cache are written by the job's driver, on the head
      - runs:/app/runs
      - cache:/home/vgaifoso/.cache/vgaifoso
    healthcheck:
      # the dashboard (which serves the job API) answers and the GCS is healthy; a public endpoint,
      # unlike /api/version, which token authentication guards
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8265/api/gcs_healthz', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 12
      start_period: 20s

  ray-worker:
    <<: *ray-node
    # No container_name and no published port, so that `--scale ray-worker=N` can start N of them;
    # Prometheus finds them all through Docker's DNS (deploy/prometheus/prometheus.yml).
    command: >-
      ray start --block
      --address=ray-head:6380
      --metrics-export-port=8080
      --num-cpus=${RAY_WORKER_NUM_CPUS:-2}
      --object-store-memory=${RAY_OBJECT_STORE_BYTES:-1000000000}
      --disable-usage-stats
    depends_on:
      ray-head:
        condition: service_healthy
    healthcheck:
      # the node's dashboard agent (default port 52365) reports its raylet healthy: the node has joined
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:52365/api/local_raylet_healthz', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 12
      start_period: 20s

  trainer:
    <<: *vgaifoso
    # Submits `vgaifoso train` to the head with `ray job submit`, follows its logs, and exits 0 only if
    # the job SUCCEEDED (services/submit.py). The experiment comes from .env.
    command: python -m services.submit
    environment:
      RAY_ADDRESS: http://ray-head:8265
      RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in .env (see .env.example)}
      VGAIFOSO_CONFIG: ${VGAIFOSO_CONFIG:-configs/main.toml}
      VGAIFOSO_ALGO: ${VGAIFOSO_ALGO:-vgaifo-so}
      VGAIFOSO_ENV: ${VGAIFOSO_ENV:-InvertedPendulum-v5}
      VGAIFOSO_TOTAL_STEPS: ${VGAIFOSO_TOTAL_STEPS:-}
      VGAIFOSO_SEED: ${VGAIFOSO_SEED:-}
      VGAIFOSO_WORKERS: ${VGAIFOSO_WORKERS:-2}
      VGAIFOSO_ENVS_PER_WORKER: ${VGAIFOSO_ENVS_PER_WORKER:-2}
      # No password here: the job's driver takes it from the head's VGAIFOSO_REDIS_PASSWORD, so that it
      # is in no argv or log (this container's, the job's entrypoint, the driver's).
      VGAIFOSO_REPLAY: redis://redis:6379/0
      # The exporter runs in the job's driver on the head and binds the head's address on the compose
      # network (its service name), not every interface; the port is not published. Prometheus
      # scrapes ray-head:9400.
      VGAIFOSO_METRICS_HOST: ray-head
      VGAIFOSO_METRICS_PORT: "9400"
      VGAIFOSO_OUT: ${VGAIFOSO_OUT:-/app/runs/compose}
      VGAIFOSO_EXTRA_ARGS: ${VGAIFOSO_EXTRA_ARGS:-}
      VGAIFOSO_SUBMISSION_ID: ${VGAIFOSO_SUBMISSION_ID:-}
      VGAIFOSO_HEAD_TIMEOUT_S: ${VGAIFOSO_HEAD_TIMEOUT_S:-300}
    depends_on:
      ray-head:
        condition: service_healthy
      ray-worker:
        condition: service_healthy
      redis:
        condition: service_healthy
    healthcheck:
      # healthy while the job it follows serves metrics (after demo recording and Ray start-up)
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://ray-head:9400/metrics', timeout=5)"]
      interval: 15s
      timeout: 10s
      retries: 4
      start_period: 300s
    restart: "no"

  prometheus:
    <<: *hardened
    image: prom/prometheus:v2.53.3
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=${PROMETHEUS_RETENTION:-15d}
      - --web.listen-address=:9090
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${PROMETHEUS_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/healthy"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  grafana:
    <<: *hardened
    image: grafana/grafana:11.3.0
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in .env (see .env.example)}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/vgaifoso/training.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards/vgaifoso:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:${GRAFANA_PORT:-3000}:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s
    restart: unless-stopped

secrets:
  extra_ca:
    file: ${VGAIFOSO_EXTRA_CA_FILE:-./deploy/no-extra-ca.pem}

volumes:
  redis-data:
  prometheus-data:
  grafana-data:
  runs:
  cache:
