# rvefarm at scale on one host: a dask scheduler, N workers and the REST service, sharing the zarr
# store on the volume "store" (mounted at /data in every container).
#
#   RVEFARM_TOKEN=$(openssl rand -hex 32) docker compose up --build --scale worker=4
#
# Only the API is published (port 8000, bearer token required for mutating requests). The dask
# scheduler executes whatever it is sent: its port 8786 and its dashboard 8787 stay on the internal
# network "farm" (no "ports:"). To look at the dask dashboard from this host, publish it on the
# loopback only, e.g. ports: ["127.0.0.1:8787:8787"]; across machines use TLS (docs/service.md).
# The commands are the project's own: a test runs the same three as local processes
# (tests/api/test_api_deployment.py).

# dask's periodic chores made rarer, as on rvefarm's local cluster (services.cluster.QUIET_DASK;
# a test keeps the two equal): with one single-threaded worker per core, their CPU is taken from
# the DEM work (docs/farm_overhead.md)
x-dask-quiet: &dask-quiet
  DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED: "False"
  DASK_DISTRIBUTED__WORKER__MEMORY__MONITOR_INTERVAL: "1s"
  DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL: "2s"
  DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__DISK: "False"
  DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL: "200ms"

x-rvefarm: &rvefarm
  build: .
  image: rvefarm:latest
  volumes:
    - store:/data
  networks: [farm]
  restart: unless-stopped

services:
  scheduler:
    <<: *rvefarm
    command: ["dask", "scheduler"]
    environment: *dask-quiet
    expose: ["8786", "8787"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8787/health', timeout=5)"]
      interval: 10s
      timeout: 6s
      retries: 5
      start_period: 10s

  worker:
    <<: *rvefarm
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--dashboard-address", ":8789"]
    environment: *dask-quiet
    expose: ["8789"]
    deploy:
      replicas: 2
    depends_on:
      scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8789/health', timeout=5)"]
      interval: 10s
      timeout: 6s
      retries: 5
      start_period: 20s

  api:
    <<: *rvefarm
    command: ["rvefarm", "serve", "--host", "0.0.0.0", "--scheduler", "tcp://scheduler:8786", "--store", "/data/store"]
    environment:
      RVEFARM_TOKEN: ${RVEFARM_TOKEN:?set RVEFARM_TOKEN (the API refuses a public address without one)}
    ports:
      - "8000:8000"
    depends_on:
      scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8000/health', timeout=5)"]
      interval: 10s
      timeout: 6s
      retries: 5
      start_period: 20s

volumes:
  store:

networks:
  farm:
