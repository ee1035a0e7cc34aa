#!/usr/bin/env bash
# Create .venv and install kinesoft with what it needs; idempotent and fast when already done.
#
#   scripts/bootstrap.sh            (what `make install`, `make demo` and `make test` run first)
#
# Order matters: torch==2.13.0 (the CPU build on this disk) goes in first so that nothing later can
# pull another torch; then `pip install -e '.[cholmod,test]'` (test = dev + the optional extras the suite
# exercises: ray, hardware, view, world, policy, lerobot). The cholmod extra (scikit-sparse) needs
# SuiteSparse headers: Debian's libsuitesparse-dev is installed when missing and we are root; otherwise
# a message says so and kinesoft is installed without it (the simulator falls back to SciPy's SuperLU).
# A stamp in .venv keyed on pyproject.toml's hash makes a second run a no-op.
# KINESOFT_SKIP_CHOLMOD=1 skips the cholmod extra (and apt-get) on purpose.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3.11}"
TORCH_VERSION="2.13.0"
STAMP="$VENV/.kinesoft-install-stamp"
HASH="$(sha256sum pyproject.toml | cut -c1-16)"

say() { printf '[bootstrap] %s\n' "$*" >&2; }

if [[ -x "$VENV/bin/python" && -f "$STAMP" && "$(cat "$STAMP")" == "$HASH"* ]]; then
    exit 0
fi

if [[ ! -x "$VENV/bin/python" ]]; then
    if ! command -v "$PYTHON" >/dev/null 2>&1; then
        if command -v python3 >/dev/null 2>&1 && python3 -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
            PYTHON=python3
        else
            say "error: $PYTHON not found. kinesoft needs Python 3.11 (Debian 12: apt-get install python3.11 python3.11-venv)."
            exit 1
        fi
    fi
    say "creating $VENV with $PYTHON"
    if ! "$PYTHON" -m venv "$VENV"; then
        rm -rf "$VENV"
        if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null 2>&1; then
            say "installing Debian's python3.11-venv"
            (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y python3.11-venv) >&2 || true
        fi
        if ! "$PYTHON" -m venv "$VENV"; then
            rm -rf "$VENV"
            say "error: '$PYTHON -m venv' failed (Debian: sudo apt-get install python3.11-venv)."
            exit 1
        fi
    fi
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check)

# 1. torch first, exactly the CPU build that lies on this disk.
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(not torch.__version__.startswith('$TORCH_VERSION'))" 2>/dev/null; then
    say "installing torch==$TORCH_VERSION"
    "${PIP[@]}" install "torch==$TORCH_VERSION"
fi

# 2. SuiteSparse headers for the cholmod extra.
have_suitesparse() {
    [[ -f /usr/include/suitesparse/cholmod.h || -f /usr/local/include/suitesparse/cholmod.h \
        || -f /usr/include/cholmod.h ]]
}
extras="cholmod,test"
if [[ -n "${KINESOFT_SKIP_CHOLMOD:-}" ]]; then
    say "KINESOFT_SKIP_CHOLMOD is set: installing without the cholmod extra (SciPy SuperLU fallback)."
    extras="test"
elif ! have_suitesparse; then
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null 2>&1; then
        say "installing Debian's libsuitesparse-dev (for the CHOLMOD solver)"
        if ! (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y libsuitesparse-dev) >&2; then
            say "warning: apt-get could not install libsuitesparse-dev"
        fi
    fi
    if ! have_suitesparse; then
        say "note: SuiteSparse headers not found (Debian: sudo apt-get install libsuitesparse-dev)."
        say "      Installing without the cholmod extra; the simulator uses its SciPy SuperLU fallback (slower)."
        extras="test"
    fi
fi

# 2b. An optimised BLAS under CHOLMOD: libsuitesparse-dev pulls Debian's reference BLAS, with which a
#     supernodal factorisation of the default finger is ~3x slower (measured 144 ms vs 50 ms).
if [[ "$extras" == "cholmod,test" ]] && ! ldconfig -p 2>/dev/null | grep -q libopenblas; then
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null 2>&1; then
        say "installing Debian's libopenblas0-pthread (fast BLAS for CHOLMOD)"
        (DEBIAN_FRONTEND=noninteractive apt-get install -y libopenblas0-pthread \
            || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y libopenblas0-pthread)) >&2 \
            || say "warning: could not install libopenblas0-pthread; CHOLMOD runs on the reference BLAS (slower)"
    else
        say "note: no OpenBLAS found; CHOLMOD will use the reference BLAS (sudo apt-get install libopenblas0-pthread)"
    fi
fi

# 2c. Debian's headless Chromium for the live view's browser test (tests/test_view.py skips without it).
if [[ ! -x /usr/bin/chromium && -z "${KINESOFT_SKIP_CHROMIUM:-}" ]]; then
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null 2>&1; then
        say "installing Debian's chromium (browser test of kinesoft view)"
        (DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium \
            || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium)) >&2 \
            || say "warning: could not install chromium; the browser test of kinesoft view will be skipped"
    else
        say "note: no /usr/bin/chromium; the browser test of kinesoft view will be skipped (apt-get install chromium)"
    fi
fi

# 3. kinesoft itself, editable.
say "installing kinesoft[$extras] (editable)"
if ! "${PIP[@]}" install -e ".[$extras]"; then
    if [[ "$extras" == "cholmod,test" ]]; then
        say "warning: installing with the cholmod extra failed (building scikit-sparse); retrying without it."
        say "         The simulator will use its SciPy SuperLU fallback (slower)."
        extras="test"
        "${PIP[@]}" install -e ".[$extras]"
    else
        exit 1
    fi
fi

"$VENV/bin/python" -c "import kinesoft, torch; assert torch.__version__.startswith('$TORCH_VERSION'), torch.__version__"
echo "$HASH $extras" > "$STAMP"
say "done ($VENV, extras: $extras)"
