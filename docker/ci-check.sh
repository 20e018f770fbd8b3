#!/usr/bin/env bash
# What CI can check of the container without a container engine: the Dockerfile's build
# steps (docker/build-steps.sh) run on this checkout into a fresh virtual environment (it sees
# the system's packages, as the image's base does after its own installs), with their own
# kernel cache, and the installed `stdloc` then serves its --help and finds its kernels.
set -euo pipefail
cd "$(dirname "$0")/.."

grep -q '^USER stdloc' Dockerfile || { echo "Dockerfile: the service must not run as root" >&2; exit 1; }
grep -q 'docker/build-steps.sh' Dockerfile || { echo "Dockerfile: build-steps.sh not run" >&2; exit 1; }
grep -A2 '^HEALTHCHECK' Dockerfile | grep -q '/readyz' || { echo "Dockerfile: no /readyz health check" >&2; exit 1; }

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
python -m venv --system-site-packages "$work/venv"
# shellcheck disable=SC1091
source "$work/venv/bin/activate"
TORCH_EXTENSIONS_DIR="$work/kernels" STDLOC_USER="" bash docker/build-steps.sh
test "$(command -v stdloc)" = "$work/venv/bin/stdloc"
python -c "import stdloc, sys; sys.exit(not stdloc.__file__.startswith('$work/venv'))"
TORCH_EXTENSIONS_DIR="$work/kernels" stdloc kernels --require >/dev/null
stdloc serve --help | grep -q -- '--ray'
echo "container build steps: ok"
