#!/usr/bin/env bash
# One entry point for a fresh machine: sets up what mitsuba-sgreflect needs, then runs it.
#   ./run.sh demo [ARGS]   render a shipped scene with sgreflect and Mitsuba's path tracer side by side
#   ./run.sh test [ARGS]   run the test suite (llvm_ad_rgb)
#   ./run.sh sgreflect ... any other sgreflect command (render, compare, ...)
# Set-up: a libLLVM >= 16 for Dr.Jit's LLVM backend (installs Debian's libllvm19 when missing),
# a virtual environment in .venv with the package and its test dependencies.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"

llvm_ok() {  # true when a libLLVM of major version >= 16 is on the loader's usual paths
    local f v
    if [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "$DRJIT_LIBLLVM_PATH" ]; then return 0; fi
    for f in /usr/lib/x86_64-linux-gnu/libLLVM*.so* /usr/lib/aarch64-linux-gnu/libLLVM*.so* \
             /usr/lib/llvm-*/lib/libLLVM*.so* /usr/lib64/libLLVM*.so* /usr/local/lib/libLLVM*.so*; do
        [ -e "$f" ] || continue
        v=$(basename "$f" | sed -E 's/^libLLVM-?([0-9]+).*/\1/')
        [[ "$v" =~ ^[0-9]+$ ]] && [ "$v" -ge 16 ] && return 0
    done
    return 1
}

ensure_llvm() {
    llvm_ok && return 0
    echo "[setup] no libLLVM >= 16 found (Dr.Jit refuses 14 and crashes with 15); installing libllvm19" >&2
    if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null; then
        echo "[setup] ERROR: cannot install libllvm19 (needs root and apt-get). Install LLVM >= 16 and/or set DRJIT_LIBLLVM_PATH to its libLLVM.so." >&2
        exit 1
    fi
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19; } >/tmp/sgreflect-apt.log 2>&1; then
        echo "[setup] ERROR: 'apt-get install libllvm19' failed (log: /tmp/sgreflect-apt.log). Install LLVM >= 16 by hand or set DRJIT_LIBLLVM_PATH." >&2
        exit 1
    fi
    llvm_ok || { echo "[setup] ERROR: libllvm19 installed but no libLLVM >= 16 found" >&2; exit 1; }
}

ensure_venv() {
    local stamp=.venv/.sgreflect-installed
    if [ ! -x .venv/bin/python ]; then
        echo "[setup] creating .venv" >&2
        python3 -m venv .venv
    fi
    if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
        echo "[setup] installing mitsuba-sgreflect and its dependencies into .venv" >&2
        .venv/bin/python -m pip install -q --upgrade pip >/dev/null
        .venv/bin/python -m pip install -q -e ".[test]"
        touch "$stamp"
    fi
}

cmd="${1:-}"; shift || true
case "$cmd" in
    demo)      ensure_llvm; ensure_venv; exec .venv/bin/sgreflect demo "$@" ;;
    test)      ensure_llvm; ensure_venv; exec .venv/bin/python -m pytest -q "$@" ;;
    sgreflect) ensure_llvm; ensure_venv; exec .venv/bin/sgreflect "$@" ;;
    setup)     ensure_llvm; ensure_venv ;;
    *) echo "usage: ./run.sh {demo|test|sgreflect ARGS|setup}" >&2; exit 2 ;;
esac
