# fedcdl: one image for every process of a run (init/prepare, router, coordinator, silos).
#
#   docker build -t fedcdl:latest .        (or: docker compose build)
#   docker run --rm fedcdl:latest --help
#
# CPU-only: torch comes from PyTorch's CPU index, so the image carries no CUDA. Where no
# registry image or package index is reachable as such, the same file builds from a local
# base image, a local torch wheel and a CA bundle (bench/compose_docker.sh does this):
#
#   mkdir -p docker-local && cp /path/torch-*.whl /etc/ssl/certs/ca-certificates.crt docker-local/
#   docker build --network host --build-arg BASE_IMAGE=local/debian-py:bookworm \
#       --build-arg TORCH=torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl \
#       --build-arg PIP_CERT=/docker-local/ca-certificates.crt -t fedcdl:latest .
#
# docker-local/ is git-ignored; what it holds reaches only the build stage, never the image.
# The base needs python3 (3.11+) with venv, and ca-certificates: python:3.11-slim, or a
# Debian bookworm minbase with python3 python3-venv ca-certificates.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# TORCH: a requirement (installed from TORCH_INDEX) or a wheel's file name in docker-local/
ARG TORCH=torch==2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# the CA bundle pip trusts (a build argument is an environment variable of each RUN)
ARG PIP_CERT=/etc/ssl/certs/ca-certificates.crt
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/fedcdl
# the local files, if any (the glob matches nothing when docker-local/ is absent; pyproject
# keeps the source list non-empty), then torch and pyproject's dependencies: code changes
# reuse these layers
COPY pyproject.toml docker-loca[l] /docker-local/
RUN case "$TORCH" in \
        *.whl) /opt/fedcdl/bin/pip install "/docker-local/$TORCH" ;; \
        *) /opt/fedcdl/bin/pip install --index-url "$TORCH_INDEX" "$TORCH" ;; \
    esac
RUN /opt/fedcdl/bin/python -c "import tomllib; print(*tomllib.load(open('/docker-local/pyproject.toml', 'rb'))['project']['dependencies'], sep=chr(10))" \
        > /tmp/requirements.txt \
    && /opt/fedcdl/bin/pip install -r /tmp/requirements.txt
# the whole build context (.dockerignore leaves out what the package does not need), so a
# package folder added to pyproject.toml needs no edit here
COPY . /src
RUN /opt/fedcdl/bin/pip install /src && /opt/fedcdl/bin/fedcdl --version

FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    FEDCDL_CACHE=/data \
    PATH=/opt/fedcdl/bin:$PATH
COPY --from=build /opt/fedcdl /opt/fedcdl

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
