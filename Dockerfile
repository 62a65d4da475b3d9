# rvefarm image: the same image runs the dask scheduler, the dask workers and the REST service
# (docker-compose.yml). Python 3.11, the project installed from this directory, no extras.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY worker ./worker
COPY macro ./macro
COPY services ./services
COPY api ./api
COPY scenes ./scenes
RUN pip install . \
    && useradd --create-home --uid 1000 rvefarm \
    && mkdir -p /data && chown rvefarm:rvefarm /data

USER rvefarm
WORKDIR /home/rvefarm
VOLUME ["/data"]
EXPOSE 8000
CMD ["rvefarm", "serve", "--host", "0.0.0.0", "--store", "/data/store"]
