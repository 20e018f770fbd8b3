#!/usr/bin/env bash
# The container's build steps (the Dockerfile runs this script), kept in a script so that CI,
# which has no container engine, runs the same steps on the checkout:
#   1. install stdloc with the service extra from the repo's own files (CPU PyTorch first);
#   2. build the native CPU kernels into $TORCH_EXTENSIONS_DIR and fail if they cannot be built;
#   3. create the unprivileged user the service runs as, owning only the kernel cache.
# Environment: TORCH_SPEC (default torch==2.13.0; a CUDA build for the CUDA image),
# STDLOC_EXTRAS (default serve), TORCH_EXTENSIONS_DIR (default /opt/stdloc/kernels),
# STDLOC_USER (default stdloc; empty: create no user, as CI does).
set -euo pipefail
cd "$(dirname "$0")/.."

export TORCH_EXTENSIONS_DIR="${TORCH_EXTENSIONS_DIR:-/opt/stdloc/kernels}"
user="${STDLOC_USER-stdloc}"

python -m pip install --no-cache-dir --quiet "${TORCH_SPEC:-torch==2.13.0}"
python -m pip install --no-cache-dir --quiet ".[${STDLOC_EXTRAS:-serve}]"
mkdir -p "$TORCH_EXTENSIONS_DIR"
stdloc kernels --require
python -c "import stdloc.service.app, stdloc.client"  # the service's imports resolve

if [ -n "$user" ]; then
    id -u "$user" >/dev/null 2>&1 || useradd --system --create-home --uid 10001 "$user"
    chown -R "$user" "$TORCH_EXTENSIONS_DIR"
fi
echo "build steps done: kernels in $TORCH_EXTENSIONS_DIR${user:+, user $user}"
