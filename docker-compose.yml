# DexStudio services. `docker compose up` runs the API (dashboard, studio, REST) and one
# worker sharing the SQLite database in the demos_db volume.
# `docker compose --profile ray up` adds a Ray head and worker; the `worker-ray` service then
# executes runs on the cluster (the database stays the record).
name: dexstudio

x-app: &app
  build: .
  image: dexstudio:latest
  environment:
    DEXSTUDIO_DB: /data/dexstudio.sqlite
  volumes:
    - demos_db:/data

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
    depends_on:
      api:
        condition: service_healthy

volumes:
  demos_db: {}
