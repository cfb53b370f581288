# relight at scale: the API, a Dask scheduler, Dask workers and PostgreSQL.
#   docker compose -f docker/compose.yaml up --build --scale worker=4
#   docker compose -f docker/compose.yaml exec api relight serve --data /data \
#       --database postgresql://relight:relight@postgres:5432/relight --create-key TENANT
# Every container that runs stages mounts the artifact store at the same path (/data):
# tasks carry absolute store paths. Change the PostgreSQL password before exposing this.
name: relight

x-image: &image
  image: relight:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: relight
      POSTGRES_PASSWORD: relight
      POSTGRES_DB: relight
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U relight -d relight"]
      interval: 5s
      timeout: 3s
      retries: 20

  scheduler:
    <<: *image
    command: ["dask", "scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    environment:
      # a task on a worker that dies 3 times fails its stage (KilledWorker)
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "2"
    ports:
      - "8787:8787"

  worker:
    <<: *image
    command: ["dask", "worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1"]
    volumes:
      - data:/data
    # share the API's process namespace: the store's clean-up of staging folders checks
    # whether their writer's pid is alive
    pid: "service:api"
    depends_on:
      - scheduler
      - api
    deploy:
      replicas: 2

  api:
    <<: *image
    command:
      - relight
      - serve
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --data
      - /data
      - --database
      - postgresql://relight:relight@postgres:5432/relight
      - --executor
      - dask://scheduler:8786
    environment:
      RELIGHT_BOOTSTRAP_KEYS: ${RELIGHT_BOOTSTRAP_KEYS:-}
      RELIGHT_RETENTION_DAYS: "7"
    ports:
      - "8000:8000"
    volumes:
      - data:/data
    depends_on:
      postgres:
        condition: service_healthy
      scheduler:
        condition: service_started

volumes:
  pgdata:
  data:
