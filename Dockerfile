# fedcdl: one image for every process of a run (init/prepare, coordinator, silos).
#
#   docker build -t fedcdl:latest .        (or: docker compose build)
#   docker run --rm fedcdl:latest --help
#
# CPU-only: the torch wheel comes from PyTorch's CPU index, so the image carries no CUDA.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    FEDCDL_CACHE=/data

# the CPU torch wheel first: `pip install .` then finds torch satisfied and adds no CUDA wheels
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /src
COPY pyproject.toml README.md ./
COPY proto ./proto
COPY topologies ./topologies
COPY runtime ./runtime
COPY silo ./silo
COPY coordinator ./coordinator
COPY launch ./launch
COPY cli ./cli
COPY fedcdl ./fedcdl
RUN pip install . && rm -rf /src

# A non-root user. /runs and /data exist in the image and belong to it, so the named
# volumes compose mounts there start out owned by that user (Docker copies ownership).
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin fedcdl \
    && mkdir -p /runs /data \
    && chown fedcdl:fedcdl /runs /data
USER fedcdl
WORKDIR /home/fedcdl
VOLUME ["/runs", "/data"]

ENTRYPOINT ["fedcdl"]
CMD ["--help"]
