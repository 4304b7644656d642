# docker-compose.yml: written by `fedcdl compose --topology gaia --overlay ring --out docker-compose.yml`.
# Edit it freely (`fedcdl compose --run-local` and Compose read any valid file), or change the
# command and run it again, which replaces the file and any edits.
# DFL cdl on gaia (11 silos, ring overlay), 10 rounds: a Zenoh router (zenohd), `init` (fedcdl prepare), the coordinator
# and 11 silo services, all Zenoh clients of tcp/router:7447 on the project's network.
#
#   docker compose -p fedcdl-gaia build
#   docker compose -p fedcdl-gaia up -d && docker compose -p fedcdl-gaia wait coordinator
#   docker compose -p fedcdl-gaia cp coordinator:/runs/dfl-cdl-dronet-gaia-ring-s0 ./runs/    # the run directory
#   docker compose -p fedcdl-gaia down -v
#
# Compose v1 (docker-compose 1.29): the same with `docker-compose`, then `docker wait` and
# `docker cp` on the coordinator's container (`docker-compose ps -q coordinator`).
# Without Docker: fedcdl compose --run-local docker-compose.yml
services:
  router:
    image: eclipse/zenoh:1.6.2
    init: true
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "8000"]
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8000/@/local/router || exit 1"]
      interval: 2s
      timeout: 2s
      retries: 30
      start_period: 2s
    restart: unless-stopped

  init:
    build: .
    image: fedcdl:latest
    command: ["prepare", "--mode", "dfl", "--algo", "cdl", "--model", "dronet", "--topology", "gaia", "--overlay", "ring", "--rounds", "10", "--local-steps", "1", "--seed", "0", "--batch-size", "32", "--image-size", "200", "--deadline", "120", "--router", "tcp/router:7447", "--run-id", "dfl-cdl-dronet-gaia-ring-s0", "--out", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--overwrite"]
    depends_on:
      router:
        condition: service_healthy
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    restart: "no"

  coordinator:
    image: fedcdl:latest
    pull_policy: never
    command: ["coordinator", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/coordinator.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-0:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "0"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-0.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-1:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "1"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-1.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-2:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "2"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-2.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-3:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "3"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-3.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-4:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "4"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-4.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-5:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "5"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-5.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-6:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "6"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-6.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-7:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "7"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-7.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-8:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "8"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-8.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-9:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "9"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-9.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

  silo-10:
    image: fedcdl:latest
    pull_policy: never
    command: ["silo", "--run-dir", "/runs/dfl-cdl-dronet-gaia-ring-s0", "--id", "10"]
    depends_on:
      router:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      PYTHONUNBUFFERED: "1"
      FEDCDL_CACHE: /data
    volumes:
      - runs:/runs
      - data:/data
    shm_size: 256m
    healthcheck:
      test: ["CMD", "test", "-f", "/runs/dfl-cdl-dronet-gaia-ring-s0/records/silo-10.jsonl"]
      interval: 5s
      timeout: 3s
      retries: 60
      start_period: 10s
    restart: "no"

volumes:
  runs: {}
  data: {}
