#!/usr/bin/env bash
# Set up a development or CI machine for tdarc-hil (Debian). Safe to run again; any cwd.
#
#   scripts/setup.sh           the venv (.venv) with the project and its test tools, exactly
#                              the versions of requirements/dev.lock (hashes checked)
#   scripts/setup.sh --vcan    also what the vcan tests need: user-mode-linux (a kernel with
#                              SocketCAN that runs as a process), kmod (insmod), can-utils
#                              (candump), iproute2 (ip) and a C compiler (for the harness's
#                              small preload shim, scripts/uml/xstate_shim.c)
#   scripts/setup.sh --js      also what the JavaScript reader tests need: Debian's nodejs and
#                              npm, and tests/js's packages exactly as its package-lock.json
#                              pins them (npm ci; again only when the lock changed)
#   --latest                   instead: a venv of its own (.venv-latest) with the newest
#                              releases within pyproject.toml's ranges, resolved now (what
#                              `scripts/test.sh --latest` tests; never used by CI)
#   --force                    reinstall the project into the venv even if nothing changed,
#                              and recompile the compiled modules (the control kernel, ...)
#
# System packages are installed only when missing and only as root (apt-get update runs at
# most once per call); without root the missing ones are listed and the vcan tests will skip.
# The venv is created with python3 (>= 3.11) if missing or broken; the lock is installed again
# only when requirements/dev.lock or pyproject.toml changed since the last successful install.
# `scripts/lock.sh` refreshes the lock.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
LOCK="$ROOT/requirements/dev.lock"

want_vcan=0
want_js=0
force=0
latest=0
for arg in "$@"; do
    case "$arg" in
        --vcan) want_vcan=1 ;;
        --js) want_js=1 ;;
        --force) force=1 ;;
        --latest) latest=1 ;;
        -h | --help)
            sed -n '2,23p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
            exit 0
            ;;
        *)
            echo "setup.sh: unknown argument '$arg' (try --help)" >&2
            exit 2
            ;;
    esac
done

log() { printf '[setup] %s\n' "$*"; }

if [[ "$latest" == 1 ]]; then
    VENV="$ROOT/.venv-latest"
else
    VENV="$ROOT/.venv"
fi
STAMP="$VENV/.tdarc-setup-stamp"
[[ -f "$LOCK" ]] || {
    echo "setup.sh: $LOCK is missing (scripts/lock.sh makes it)" >&2
    exit 1
}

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
if [[ "$want_js" == 1 ]]; then
    have node || missing+=(nodejs)
    have npm || missing+=(npm)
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

pip_quiet=(--quiet --disable-pip-version-check)
if [[ "$latest" == 1 ]]; then
    want_stamp="latest $(date -u +%F) $(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
else
    want_stamp="$(cat "$ROOT/pyproject.toml" "$LOCK" | sha256sum | cut -d' ' -f1)"
fi
have_stamp="$(cat "$STAMP" 2>/dev/null || true)"
if [[ "$force" == 1 || "$want_stamp" != "$have_stamp" ]] \
    || ! "$VENV/bin/python" -c 'import importlib.metadata as m; m.version("tdarc-hil")' >/dev/null 2>&1; then
    rm -f "$STAMP"
    if [[ "$latest" == 1 ]]; then
        # the newest releases that pyproject.toml's ranges admit, resolved today
        log "pip install --upgrade --upgrade-strategy eager -e '.[test,sweep]' into $VENV"
        "$VENV/bin/python" -m pip install "${pip_quiet[@]}" --upgrade pip
        "$VENV/bin/python" -m pip install "${pip_quiet[@]}" --upgrade --upgrade-strategy eager \
            -e "${ROOT}[test,sweep]"
    else
        # exactly the lock: every package pinned, every file's hash checked, nothing resolved
        # here; then the project itself, editable, built by the locked hatchling
        log "pip install --require-hashes -r requirements/dev.lock into $VENV"
        "$VENV/bin/python" -m pip install "${pip_quiet[@]}" --require-hashes --no-deps -r "$LOCK"
        log "pip install --no-deps --no-build-isolation -e . into $VENV"
        "$VENV/bin/python" -m pip install "${pip_quiet[@]}" --no-deps --no-build-isolation -e "$ROOT"
        "$VENV/bin/python" -m pip check >/dev/null || {
            "$VENV/bin/python" -m pip check >&2
            echo "setup.sh: the lock does not satisfy the project's requirements: run scripts/lock.sh" >&2
            exit 1
        }
    fi
    echo "$want_stamp" >"$STAMP"
else
    log "$VENV is up to date with pyproject.toml and the lock"
fi

# --- the compiled modules (tdarc_hil.base.compiled.MODULES, the control kernel first, mypyc) ----
# Each skipped when already built from its source; without a C compiler or the Python headers
# it warns and the interpreted modules run; a failed build where both exist is an error.
# The builds sit beside the sources, shared by .venv and .venv-latest, whose mypyc may differ:
# they are rebuilt when the venv that built them is not this one or was set up again since.
built_for="$ROOT/build/.compiled-for"
build_args=()
[[ "$force" == 1 || "$(cat "$built_for" 2>/dev/null || true)" != "$VENV $want_stamp" ]] \
    && build_args+=(--force)
"$VENV/bin/python" "$ROOT/scripts/build_compiled.py" ${build_args[@]+"${build_args[@]}"}
mkdir -p "$ROOT/build"
echo "$VENV $want_stamp" >"$built_for"

# --- the JavaScript clients (tests/js: @mcap/core; tests/js-ws: @foxglove/ws-protocol), each
# pinned by its package-lock.json -------------------------------------------------------------
if [[ "$want_js" == 1 ]]; then
    for JS in "$ROOT/tests/js" "$ROOT/tests/js-ws"; do
        js_name="tests/$(basename "$JS")"
        js_stamp="$JS/node_modules/.tdarc-setup-stamp"
        js_want="$(sha256sum "$JS/package-lock.json" | cut -d' ' -f1)"
        if ! have npm; then
            log "WARNING: no npm: the tests of $js_name will skip (run as root to install nodejs)"
        elif [[ "$force" == 1 || "$(cat "$js_stamp" 2>/dev/null || true)" != "$js_want" ]]; then
            log "npm ci in $js_name"
            (cd "$JS" && npm ci --no-audit --no-fund --loglevel=error)
            echo "$js_want" >"$js_stamp"
        else
            log "$js_name/node_modules is up to date with its package-lock.json"
        fi
    done
fi
log "done"
