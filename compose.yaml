# tetrapipe as a service: PostgreSQL, the Prefect server on it, the deployments, a worker of
# the process pool, and (profile "dask") a Dask scheduler with workers for `--runner dask`.
#
#   cp docker/.env.example docker/.env        # then set a real POSTGRES_PASSWORD and
#                                             # PREFECT_SERVER_API_AUTH_STRING (user:password)
#   docker compose --env-file docker/.env up -d --build
#   docker compose --env-file docker/.env --profile dask up -d     # + Dask scale-out
#
# Secured by default: the Prefect API (whoever reaches it can run commands on the process
# pool's workers) needs PREFECT_SERVER_API_AUTH_STRING, which compose refuses to start
# without, and is published on 127.0.0.1 only; the Dask scheduler (it runs any pickled
# function a client sends) is not published at all: compose.dask-ports.yaml publishes it on
# 127.0.0.1 for builds started on the host. Builds take only the dask_address on
# TETRAPIPE_DASK_ALLOW.
#
# Source meshes go in the `source` volume (/data/source), datasets come out in `output`
# (/data/out); every worker mounts both, so a record is written by the container that fitted
# it. See README "Running as a service".

x-tetrapipe: &tetrapipe
  image: tetrapipe:cpu
  build:
    context: .
    dockerfile: docker/Dockerfile
  # no env_file here: the database credentials go to postgres and the server only
  environment:
    PREFECT_API_URL: http://prefect-server:4200/api
    PREFECT_API_AUTH_STRING: ${PREFECT_SERVER_API_AUTH_STRING:?set PREFECT_SERVER_API_AUTH_STRING (user:password) in docker/.env}
    PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    # the only Dask scheduler a build-dataset run may use (tetrapipe.flows.build.check_dask_address)
    TETRAPIPE_DASK_ALLOW: dask-scheduler:8786
  volumes:
    - source:/data/source
    - output:/data/out
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    env_file: [docker/.env]
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$$POSTGRES_USER\" -d \"$$POSTGRES_DB\""]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  prefect-server:
    <<: *tetrapipe
    entrypoint: ["prefect"]
    command: ["server", "start", "--host", "0.0.0.0", "--port", "4200"]
    environment:
      PREFECT_SERVER_DATABASE_DRIVER: postgresql+asyncpg
      PREFECT_SERVER_DATABASE_HOST: postgres
      PREFECT_SERVER_DATABASE_PORT: "5432"
      PREFECT_SERVER_DATABASE_USER: ${POSTGRES_USER:?copy docker/.env.example to docker/.env}
      PREFECT_SERVER_DATABASE_PASSWORD: ${POSTGRES_PASSWORD:?copy docker/.env.example to docker/.env}
      PREFECT_SERVER_DATABASE_NAME: ${POSTGRES_DB:?copy docker/.env.example to docker/.env}
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_SERVER_API_AUTH_STRING:?set PREFECT_SERVER_API_AUTH_STRING (user:password) in docker/.env}
      PREFECT_UI_API_URL: http://localhost:${PREFECT_PORT:-4200}/api
    volumes: []
    ports:
      # this host only (an SSH tunnel or a TLS proxy for remote access); /api/health is
      # the one route answered without the auth string
      - "127.0.0.1:${PREFECT_PORT:-4200}:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:4200/api/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30
      start_period: 20s

  # one-shot: registers build-dataset, train, sample, evaluate (source/out defaults set to
  # the volumes) and creates the process pool; rerun with `docker compose run --rm register`
  register:
    <<: *tetrapipe
    command: ["deploy", "--pool", "${TETRAPIPE_POOL:-tetrapipe}", "--source", "/data/source", "--out", "/data/out"]
    restart: "no"
    depends_on:
      prefect-server:
        condition: service_healthy

  worker:
    <<: *tetrapipe
    entrypoint: ["prefect"]
    command: ["worker", "start", "--pool", "${TETRAPIPE_POOL:-tetrapipe}", "--type", "process", "--with-healthcheck"]
    depends_on:
      prefect-server:
        condition: service_healthy
      register:
        condition: service_completed_successfully
    healthcheck:
      # --with-healthcheck serves /health on PREFECT_WORKER_WEBSERVER_PORT (8080)
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8080/health', timeout=3)"]
      interval: 15s
      timeout: 5s
      retries: 5
      start_period: 30s

  dask-scheduler:
    <<: *tetrapipe
    profiles: [dask]
    entrypoint: ["dask"]
    command: ["scheduler", "--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    volumes: []
    # not published: reachable on the compose network only (compose.dask-ports.yaml
    # publishes 8786/8787 on 127.0.0.1)
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8787/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 20

  # one process of one thread per container (scale with `--scale dask-worker=N`); the
  # preload puts torch, drjit and BLAS on one thread, as in tetrapipe's own worker processes.
  # Builds use it with: tetrapipe build ... --runner dask --dask-address tcp://dask-scheduler:8786
  dask-worker:
    <<: *tetrapipe
    profiles: [dask]
    entrypoint: ["dask"]
    command: ["worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1",
              "--dashboard-address", ":8789",
              "--preload", "from tetrapipe.flows.worker_init import init_worker; init_worker(orphan_check_s=0)"]
    deploy:
      replicas: 2
    depends_on:
      dask-scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8789/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 10

volumes:
  source:
  output:
  pgdata:
