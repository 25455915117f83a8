#!/usr/bin/env bash
# One entry point for a fresh machine: sets up what is missing, then runs a job.
#   scripts/dev.sh demo   [args]   the main job (see README)
#   scripts/dev.sh test   [pytest args]   ruff check, then the test suite
#   scripts/dev.sh bench  SCRIPT [args]   a benchmark from scripts/
#   scripts/dev.sh python [args]   the project's Python, set up
# Creates or reuses .venv beside this repo, installs the package and its extras there, and
# installs a system libLLVM >= 16 when only an older one is present (Dr.Jit's llvm_* variants abort
# with LLVM 14/15, the Debian 12 default).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
job="${1:-}"; shift || true
VENV="${PM_VENV:-$here/.venv}"

die() { echo "pm_medium setup: $*" >&2; exit 1; }

llvm_major() {  # newest libLLVM major version the dynamic loader knows, or 0
    { ldconfig -p 2>/dev/null || true; } | grep -oE 'libLLVM(-|\.so\.)[0-9]+' \
        | grep -oE '[0-9]+$' | sort -n | tail -n 1 || true
}

as_root() {
    if [ "$(id -u)" = 0 ]; then "$@"
    elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo -n "$@"
    else return 1; fi
}

ensure_llvm() {
    [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "$DRJIT_LIBLLVM_PATH" ] && return 0
    local v; v="$(llvm_major)"; v="${v:-0}"
    [ "$v" -ge 16 ] && return 0
    command -v apt-get >/dev/null 2>&1 || die "found libLLVM ${v/#0/none}, need >= 16 and there is no apt-get. Install LLVM 16 or newer (e.g. libllvm19) or set DRJIT_LIBLLVM_PATH to its libLLVM.so."
    echo "pm_medium setup: libLLVM ${v/#0/none} is too old for Dr.Jit; installing libllvm19 with apt-get" >&2
    if ! { as_root apt-get update -qq && { as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 \
            || as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm16; }; } >/dev/null; then
        die "could not install libllvm19 (needs root). Run: sudo apt-get install -y libllvm19   (or set DRJIT_LIBLLVM_PATH)"
    fi
}

ensure_venv() {
    if [ ! -x "$VENV/bin/python" ]; then
        python3 -m venv "$VENV" 2>/dev/null || {
            as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null 2>&1 \
                || die "python3 -m venv failed. Run: sudo apt-get install -y python3-venv"
            python3 -m venv "$VENV"; }
    fi
    local extras="$1" stamp="$VENV/.pm-stamp-$1"
    local want; want="$(sha1sum pyproject.toml | cut -d' ' -f1)"
    if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
        echo "pm_medium setup: installing pm_medium[$extras] into $VENV" >&2
        "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
        "$VENV/bin/python" -m pip install -q -e ".[$extras]"
        echo "$want" > "$stamp"
    fi
}

case "$job" in
    demo)   ensure_llvm; ensure_venv test; exec "$VENV/bin/python" -m pm_medium.tools.demo "$@" ;;
    test)   ensure_llvm; ensure_venv test
            # Lint and format check first (ruff, configured in pyproject.toml): fast, and they fail the run.
            "$VENV/bin/ruff" check --quiet "$here" || die "ruff check failed (see above); fix, or run ruff check --fix"
            "$VENV/bin/ruff" format --check --quiet "$here" || die "ruff format --check failed: run ruff format"
            exec "$VENV/bin/python" -m pytest "$@" ;;
    bench)  ensure_llvm; ensure_venv test,bench; s="${1:?scripts/dev.sh bench SCRIPT}"; shift
            exec "$VENV/bin/python" "scripts/${s%.py}.py" "$@" ;;
    render) ensure_llvm; ensure_venv test; exec "$VENV/bin/pm-render" "$@" ;;
    python) ensure_llvm; ensure_venv test,bench; exec "$VENV/bin/python" "$@" ;;
    *) echo "usage: scripts/dev.sh {demo|test|bench SCRIPT|render|python} [args]" >&2; exit 2 ;;
esac
