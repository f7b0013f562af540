#!/usr/bin/env bash
# Installs what ssr-gpu needs on a fresh Debian/Ubuntu machine. Idempotent; safe to re-run.
#
#   bash scripts/setup.sh            what building and running the engine needs: Mesa's software
#                                    Vulkan (lavapipe, used when there is no GPU) and GL (llvmpipe,
#                                    for the GL fallback's tests), a C toolchain,
#                                    cmake and nasm (the vendored libjpeg-turbo is built from source),
#                                    CA certificates (cargo downloads the crates over HTTPS)
#   bash scripts/setup.sh --python   also the Python tools: a virtual environment `.venv` at the
#                                    repository root with tools/requirements.txt (torch, numpy,
#                                    OpenCV, ...), and `.venv-devkit` with tools/requirements-devkit.txt
#                                    (the nuscenes-devkit pins numpy < 2, so it gets its own),
#                                    and the Python module `ssr_gpu` (python/): maturin builds its
#                                    abi3 wheel into target/wheels, pip installs it into .venv
#
# Nothing is ever installed into the system Python (PEP 668). The demo needs no Python at all.
set -euo pipefail
cd "$(dirname "$0")/.."

python=0
for a in "$@"; do
    case "$a" in
        --python) python=1 ;;
        *) echo "setup.sh: unknown option $a (use --python)" >&2; exit 2 ;;
    esac
done

# --- Rust toolchain ----------------------------------------------------------------------------
# Not installed here: rustup installs it for the user (a distribution's packaged Rust is usually
# older than wgpu needs: Debian 12 has 1.63).
rust_needed="$(sed -n 's/^rust-version *= *"\(.*\)"/\1/p' Cargo.toml)"
if ! command -v cargo >/dev/null || ! command -v rustc >/dev/null; then
    echo "setup: no Rust toolchain on PATH (cargo, rustc): install Rust $rust_needed or newer with" \
        "rustup, then open a new shell (or run '. ~/.cargo/env') and re-run" >&2
    exit 1
fi
rust_have="$(rustc --version | cut -d' ' -f2)"
if ! printf '%s\n%s\n' "$rust_needed" "$rust_have" | sort -V -C; then
    echo "setup: rustc $rust_have ($(command -v rustc)) is older than the $rust_needed this project" \
        "needs: update it ('rustup update') or put a newer toolchain first on PATH" >&2
    exit 1
fi

# --- system packages --------------------------------------------------------------------------
missing=()
have_pkg() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q 'ok installed'; }
need() {  # need PACKAGE [COMMAND-OR-FILE-TEST...]: missing when none of the tests passes
    local pkg="$1"; shift
    if command -v dpkg-query >/dev/null && have_pkg "$pkg"; then return; fi
    for t in "$@"; do eval "$t" >/dev/null 2>&1 && return; done
    missing+=("$pkg")
}
# cargo downloads the crates over HTTPS and needs the system's CA certificates (a stock Debian has none)
need ca-certificates '[ -s /etc/ssl/certs/ca-certificates.crt ]'
need libvulkan1 'ldconfig -p | grep -q libvulkan.so.1'
need mesa-vulkan-drivers 'ls /usr/share/vulkan/icd.d/lvp_icd*.json'
# The GL fallback on Mesa's llvmpipe (tests/gl_backend.rs): wgpu opens GL through EGL, i.e. the
# libEGL.so.1 loader (libegl1), Mesa's EGL vendor library (libegl-mesa0) and llvmpipe itself
# (swrast_dri.so, in libgl1-mesa-dri).
need libegl1 'ldconfig -p | grep -q libEGL.so.1'
need libegl-mesa0 'ls /usr/share/glvnd/egl_vendor.d/*mesa*.json'
need libgl1-mesa-dri 'ls /usr/lib/*/dri/swrast_dri.so'
need gcc 'command -v cc'
need g++ 'command -v c++'
need make 'command -v make'
need cmake 'command -v cmake'
need nasm 'command -v nasm'
need pkg-config 'command -v pkg-config'
if [ "$python" = 1 ]; then
    need python3 'command -v python3'
    # venv + ensurepip: Debian splits them out of python3
    need python3-venv 'python3 -c "import ensurepip, venv"'
fi
if [ "${#missing[@]}" -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing ${missing[*]}" >&2
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    else
        echo "setup: missing system packages: ${missing[*]}" >&2
        echo "setup: install them (Debian/Ubuntu: sudo apt-get install ${missing[*]}) and re-run" >&2
        exit 1
    fi
fi

# --- Python tools, in virtual environments -----------------------------------------------------
# A venv is (re)built when its requirements file changed since it was last installed (stamp file).
# pip keeps no wheel cache (--no-cache-dir): the cache would double the disk the venv takes. The
# free space is checked first, so that a full disk is a clear message, not pip's OSError half-way.
make_venv() {  # make_venv DIR REQUIREMENTS DOWNLOAD-SIZE NEEDED-MIB
    local dir="$1" req="$2" size="$3" need_mib="$4" stamp="$1/.requirements.sha256" sum free_mib
    sum="$(sha256sum "$req" | cut -d' ' -f1)"
    if [ -x "$dir/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$sum" ]; then return; fi
    rm -rf "$dir"
    free_mib="$(df -Pm . | awk 'NR==2 {print $4}')"
    if [ -n "$free_mib" ] && [ "$free_mib" -lt "$need_mib" ]; then
        echo "setup: $dir needs about $need_mib MiB of free disk (installed size plus the largest wheel" >&2
        echo "setup: while it unpacks); $(pwd) has $free_mib MiB free. Free some space and re-run." >&2
        exit 1
    fi
    echo "setup: creating $dir from $req (the first time this downloads $size of wheels)" >&2
    python3 -m venv "$dir"
    "$dir/bin/python" -m pip install -q --no-cache-dir -r "$req"
    echo "$sum" > "$stamp"
}
# The Python module: one abi3 wheel (every CPython >= 3.9) by maturin (from PyPI, into .venv), then
# pip-installed into .venv. Skipped when the installed wheel was built from the current sources
# (stamp: a hash of the engine's and the module's sources, the shaders and Cargo.lock).
build_python_module() {
    local stamp=.venv/.ssr_gpu-wheel.sha256 sum wheel
    "$(pwd)/.venv/bin/python" -m pip install -q --no-cache-dir -r python/requirements-build.txt
    sum="$(find src shaders python/src python/ssr_gpu python/Cargo.toml python/pyproject.toml Cargo.toml \
        Cargo.lock tests/golden/seed7/recipe.json -type f -not -path '*/__pycache__/*' | LC_ALL=C sort \
        | xargs sha256sum | sha256sum | cut -d' ' -f1)"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$sum" ] && ls target/wheels/ssr_gpu-*.whl >/dev/null 2>&1 \
        && .venv/bin/python -c 'import ssr_gpu' 2>/dev/null; then
        return
    fi
    echo "setup: building the Python module ssr_gpu (maturin build --release) into .venv" >&2
    rm -f target/wheels/ssr_gpu-*.whl
    .venv/bin/python -m maturin build --release --locked --quiet --manifest-path python/Cargo.toml --out target/wheels >&2
    wheel="$(ls target/wheels/ssr_gpu-*.whl)"
    .venv/bin/python -m pip install -q --no-cache-dir --no-deps --force-reinstall "$wheel"
    echo "$sum" > "$stamp"
}
if [ "$python" = 1 ]; then
    # measured: 5.6 GiB installed, the largest wheel under 1 GiB
    make_venv .venv tools/requirements.txt "about 3 GB (torch with its CUDA libraries)" 7000
    if [ -f tools/requirements-devkit.txt ]; then
        make_venv .venv-devkit tools/requirements-devkit.txt "about 150 MB" 800
    fi
    build_python_module
fi

# Mesa complains on every instance creation without a valid runtime dir.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    echo "setup: note: set XDG_RUNTIME_DIR to silence Mesa's warnings" >&2
fi
