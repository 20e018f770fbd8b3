# stdloc serve in a container (CPU). Build from the repository root:
#
#   docker build -t stdloc .
#   docker run -p 8000:8000 -v $PWD/maps:/maps:ro -v $PWD/weights:/weights:ro \
#       -e STDLOC_API_KEY=... stdloc /maps/office
#
# CUDA variant (docs/service.md): --build-arg BASE=<a CUDA runtime image with Python 3.11>
# --build-arg TORCH_SPEC="torch==2.13.0" with the CUDA wheel index in PIP_EXTRA_INDEX_URL,
# and `docker run --gpus all ... stdloc --device cuda /maps/office`.
ARG BASE=python:3.11-slim
FROM ${BASE}

ARG TORCH_SPEC="torch==2.13.0"
ARG PIP_EXTRA_INDEX_URL=""
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    TORCH_EXTENSIONS_DIR=/opt/stdloc/kernels \
    STDLOC_WEIGHTS_DIR=/weights \
    STDLOC_OFFLINE=1 \
    PYTHONUNBUFFERED=1

# the native kernels are compiled at build time (g++ and ninja), never on a first request
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++ \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/stdloc/src
COPY pyproject.toml README.md ./
COPY src ./src
COPY docker ./docker
RUN TORCH_SPEC="${TORCH_SPEC}" bash docker/build-steps.sh

USER stdloc
WORKDIR /home/stdloc
EXPOSE 8000
# liveness is /healthz; the container is healthy once /readyz says every map warmed up
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"
ENTRYPOINT ["stdloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
CMD ["/maps/map"]
