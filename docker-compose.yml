# DexStudio services.
#   docker compose up                  API (dashboard, studio, REST) + one local worker, sharing
#                                      the SQLite database in the demos_db volume
#   docker compose --profile ray up    adds a Ray head and a Ray worker node; `worker-ray`
#                                      executes runs on that cluster (the database stays the record)
# The API binds 0.0.0.0 inside its container only; the host publishes it on 127.0.0.1.
name: dexstudio

x-app: &app
  build: .
  image: dexstudio:latest
  environment:
    DEXSTUDIO_DB: /data/dexstudio.sqlite
    RAY_AUTH_MODE: ${RAY_AUTH_MODE:-token}
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}
  volumes:
    - demos_db:/data
  restart: unless-stopped

services:
  api:
    <<: *app
    command: ["dexstudio", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health')"]
      interval: 10s
      timeout: 5s
      retries: 5

  worker:
    <<: *app
    command: ["dexstudio", "worker", "--concurrency", "1"]
    stop_signal: SIGTERM
    stop_grace_period: 60s
    depends_on:
      api:
        condition: service_healthy

  ray-head:
    <<: *app
    profiles: ["ray"]
    command: ["ray", "start", "--head", "--block", "--port", "6379", "--num-cpus", "2",
              "--include-dashboard", "false", "--disable-usage-stats"]
    shm_size: "2gb"

  ray-worker:
    <<: *app
    profiles: ["ray"]
    command: ["ray", "start", "--block", "--address", "ray-head:6379", "--disable-usage-stats"]
    shm_size: "2gb"
    depends_on:
      - ray-head

  worker-ray:
    <<: *app
    profiles: ["ray"]
    command: ["dexstudio", "worker", "--backend", "ray", "--ray-address", "ray-head:6379"]
    stop_signal: SIGTERM
    stop_grace_period: 60s
    depends_on:
      - ray-head
      - api

volumes:
  demos_db: {}
