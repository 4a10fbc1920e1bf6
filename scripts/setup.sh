#!/usr/bin/env bash
# Set up a development or CI machine for tdarc-hil (Debian). Safe to run again; any cwd.
#
#   scripts/setup.sh           the venv (.venv) with the project and its test tools
#   scripts/setup.sh --vcan    also what the vcan tests need: user-mode-linux (a kernel with
#                              SocketCAN that runs as a process), kmod (insmod), can-utils
#                              (candump), iproute2 (ip) and a C compiler (for the harness's
#                              small preload shim, scripts/uml/xstate_shim.c)
#   --force                    reinstall the project into the venv even if nothing changed,
#                              and recompile the compiled modules (the control kernel, ...)
#
# System packages are installed only when missing and only as root (apt-get update runs at
# most once per call); without root the missing ones are listed and the vcan tests will skip.
# The venv is created with python3 (>= 3.11) if missing or broken; `pip install -e '.[test,sweep]'`
# runs again only when pyproject.toml changed since the last successful install.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.tdarc-setup-stamp"

want_vcan=0
force=0
for arg in "$@"; do
    case "$arg" in
        --vcan) want_vcan=1 ;;
        --force) force=1 ;;
        -h | --help)
            sed -n '2,15p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
            exit 0
            ;;
        *)
            echo "setup.sh: unknown argument '$arg' (try --help)" >&2
            exit 2
            ;;
    esac
done

log() { printf '[setup] %s\n' "$*"; }

have() { command -v "$1" >/dev/null 2>&1 || PATH="$PATH:/usr/sbin:/sbin" command -v "$1" >/dev/null 2>&1; }

apt_updated=0
apt_install() {
    # apt_install PACKAGE...: install as root, non-interactively, updating the lists once.
    if [[ "$(id -u)" != 0 ]]; then
        log "WARNING: missing system packages: $* (run as root: apt-get install -y $*)"
        return 0
    fi
    if ! have apt-get; then
        log "WARNING: missing $* and no apt-get to install them with"
        return 0
    fi
    if [[ "$apt_updated" == 0 ]]; then
        log "apt-get update"
        DEBIAN_FRONTEND=noninteractive apt-get update -qq
        apt_updated=1
    fi
    log "apt-get install $*"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

python_ok() {
    # python_ok INTERPRETER: true if it runs and is Python >= 3.11.
    "$1" -c 'import sys; sys.exit(sys.version_info < (3, 11))' >/dev/null 2>&1
}

# --- system packages --------------------------------------------------------------------------
missing=()
if ! have python3 || ! python_ok python3 || ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
    missing+=(python3 python3-venv)
fi
if [[ "$want_vcan" == 1 ]]; then
    have linux.uml || missing+=(user-mode-linux)
    have insmod || missing+=(kmod)
    have candump || missing+=(can-utils)
    have ip || missing+=(iproute2)
    have cc || missing+=(gcc libc6-dev)
fi
if ((${#missing[@]})); then
    apt_install "${missing[@]}"
fi

# --- the venv ---------------------------------------------------------------------------------
if [[ -d "$VENV" ]] && ! python_ok "$VENV/bin/python"; then
    log "$VENV is broken or too old: recreating it"
    rm -rf "$VENV"
fi
if [[ ! -d "$VENV" ]]; then
    python_ok python3 || {
        echo "setup.sh: python3 >= 3.11 is needed (found: $(python3 -V 2>&1 || echo none))" >&2
        exit 1
    }
    log "creating $VENV with $(python3 -V)"
    python3 -m venv "$VENV"
    rm -f "$STAMP"
fi

want_stamp="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
have_stamp="$(cat "$STAMP" 2>/dev/null || true)"
if [[ "$force" == 1 || "$want_stamp" != "$have_stamp" ]] \
    || ! "$VENV/bin/python" -c 'import importlib.metadata as m; m.version("tdarc-hil")' >/dev/null 2>&1; then
    log "pip install -e '.[test,sweep]' into $VENV"
    rm -f "$STAMP"
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -e "${ROOT}[test,sweep]"
    echo "$want_stamp" >"$STAMP"
else
    log "$VENV is up to date with pyproject.toml"
fi

# --- the compiled modules (tdarc_hil.base.compiled.MODULES, the control kernel first, mypyc) ----
# Each skipped when already built from its source; without a C compiler or the Python headers
# it warns and the interpreted modules run; a failed build where both exist is an error.
build_args=()
[[ "$force" == 1 ]] && build_args+=(--force)
"$VENV/bin/python" "$ROOT/scripts/build_compiled.py" ${build_args[@]+"${build_args[@]}"}
log "done"
