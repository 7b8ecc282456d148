# The function image (CPU): `python -m minions.runtime`, configured by MINIONS_* variables.
# Build from the repository root:
#   docker build -f infra/image/Dockerfile -t <registry>/minions:0.1.0 .
# Layers, cheapest to rebuild last: torch, then the other dependencies (from
# pyproject.toml only), then the source. Editing minions/ rebuilds one small layer.
FROM python:3.12-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/minions

# torch, pinned as pyproject.toml pins it, from the CPU-only index (no CUDA libraries)
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"

# the other dependencies, read from pyproject.toml with an empty package in place of the source
COPY pyproject.toml README.md ./
RUN mkdir -p minions && touch minions/__init__.py \
    && pip install . && pip uninstall -y minions && rm -rf minions build ./*.egg-info

# the source: the only layer most changes rebuild
COPY minions ./minions
RUN pip install --no-deps . && rm -rf build ./*.egg-info \
    && python -c "import minions.runtime.server"

RUN useradd --uid 10001 --no-create-home --shell /usr/sbin/nologin minions
USER 10001

ENV MINIONS_HOST=0.0.0.0 MINIONS_PORT=50051
EXPOSE 50051

# the port answers once the gRPC server is up (the health service itself needs the run token)
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, socket; socket.create_connection(('127.0.0.1', int(os.environ.get('MINIONS_PORT', '50051'))), 2).close()"]

# -P: the working directory is not put on sys.path (no module there is imported)
ENTRYPOINT ["python", "-P", "-m", "minions.runtime"]
