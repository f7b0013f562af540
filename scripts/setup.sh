#!/usr/bin/env bash
# Installs what ssr-gpu needs on a fresh Debian/Ubuntu machine: Mesa's software Vulkan (lavapipe),
# used when there is no GPU, and the Python packages of tools/. Idempotent; safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libvulkan.so.1' || ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
    else
        echo "setup: please install Vulkan (Debian: apt-get install mesa-vulkan-drivers libvulkan1)" >&2
    fi
fi

# Python tools (reference model, converter, golden generator, their tests).
if [ -f tools/requirements.txt ] && command -v python3 >/dev/null; then
    if ! python3 -c 'import torch, numpy, safetensors, pytest' >/dev/null 2>&1; then
        python3 -m pip install -q -r tools/requirements.txt
    fi
fi

# Mesa complains on every instance creation without a valid runtime dir.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    echo "setup: note: set XDG_RUNTIME_DIR to silence Mesa's warnings" >&2
fi
