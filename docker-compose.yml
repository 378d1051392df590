# HiL-OBC Lab for one station: `cp .env.example .env && docker compose up` (README, "Lab
# deployment"). Services:
#   db       PostgreSQL 16, its data in the named volume `pgdata`;
#   migrate  `hilobc db upgrade`, once per start: the schema is at head before anything uses it
#            (a second start finds it done and exits 0);
#   server   `hilobc serve`: the loop, the REST API and the dashboard (/dashboard/) on one port,
#            published on 127.0.0.1 unless HILOBC_PUBLISH_HOST says otherwise;
#   trainer  `hilobc trainer`: claims the rounds the server queues (external trainer mode),
#            under the profile `cpu`; trainer-gpu is the same with one NVIDIA GPU reserved,
#            under `gpu`. COMPOSE_PROFILES in .env (cpu by default) starts exactly one.
# The viser port is never published: viser checks no token and no Origin, so the API proxies it
# behind the login (README, "Security"). tests/e2e/test_topology.py runs this file's services
# as processes, with exactly the environment given here.

x-hilobc: &hilobc
  image: hilobc-lab:latest
  build: .
  restart: unless-stopped
  volumes:
    - models:/data/models  # checkpoints: written by the trainer, loaded by the server
  environment: &hilobc-env
    HILOBC_DB_URL: postgresql+psycopg://hilobc:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@db:5432/hilobc
    HILOBC_MODELS_DIR: /data/models
    HILOBC_API_TOKEN: ${HILOBC_API_TOKEN:?set HILOBC_API_TOKEN in .env}
    HILOBC_STATION: ${HILOBC_STATION:-station-1}
    HILOBC_TRAINER_MODE: external
    HILOBC_ROUND_SCALE: ${HILOBC_ROUND_SCALE:-smoke}

services:
  db:
    image: postgres:16-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: hilobc
      POSTGRES_DB: hilobc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "hilobc", "-d", "hilobc"]
      interval: 5s
      timeout: 5s
      retries: 20

  migrate:
    <<: *hilobc
    command: ["hilobc", "db", "upgrade"]
    restart: "no"
    healthcheck:
      disable: true
    depends_on:
      db:
        condition: service_healthy

  server:
    <<: *hilobc
    command: ["hilobc", "serve"]
    environment:
      <<: *hilobc-env
      HILOBC_HOST: 0.0.0.0  # inside the container; the published port is what is exposed
      HILOBC_PORT: "8000"
      HILOBC_AGENT: ${HILOBC_AGENT:-weak}
      HILOBC_SUPERVISOR_NAME: ${HILOBC_SUPERVISOR_NAME:-supervisor}
      HILOBC_ALLOWED_HOSTS: ${HILOBC_ALLOWED_HOSTS:-[]}
    ports:
      - "${HILOBC_PUBLISH_HOST:-127.0.0.1}:${HILOBC_API_PORT:-8000}:8000"
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully

  trainer:
    <<: *hilobc
    profiles: ["cpu"]  # COMPOSE_PROFILES in .env picks one trainer: cpu (this) or gpu
    command: ["hilobc", "trainer", "--threads", "${HILOBC_TRAINER_THREADS:-2}"]
    healthcheck:
      disable: true
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully

  trainer-gpu:
    <<: *hilobc
    profiles: ["gpu"]
    command: ["hilobc", "trainer", "--threads", "${HILOBC_TRAINER_THREADS:-2}"]
    healthcheck:
      disable: true
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully

volumes:
  pgdata:
  models:
