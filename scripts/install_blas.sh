#!/usr/bin/env bash
# Install Debian's OpenBLAS (headers and the -lopenblas link target) for PyTensor, if missing.
set -euo pipefail
if dpkg -s libopenblas-dev >/dev/null 2>&1; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install_blas: libopenblas-dev is missing and apt-get is unavailable;" \
         "install OpenBLAS and make -lopenblas linkable, then re-run make install" >&2
    exit 1
fi
sudo_cmd=""
if [ "$(id -u)" -ne 0 ]; then
    sudo_cmd="sudo"
fi
# Quiet when it works; on failure, everything apt and dpkg said goes to stderr.
log=$(mktemp)
trap 'rm -f "$log"' EXIT
echo "install_blas: installing libopenblas-dev with apt-get"
if ! { $sudo_cmd apt-get update -qq &&
       DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq libopenblas-dev; } \
       >"$log" 2>&1; then
    cat "$log" >&2
    echo "install_blas: apt-get failed (its output is above)" >&2
    exit 1
fi
