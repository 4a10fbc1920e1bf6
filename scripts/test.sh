#!/usr/bin/env bash
# The project's test command (the README's, and what .ci/run runs):
#
#   1. scripts/setup.sh --vcan --js
#                                 venv + project, what the vcan tests need, and Node with the
#                                 npm packages of the JavaScript reader tests (tests/js)
#   2. ruff check .
#   3. mypy                       (files and strictness from pyproject.toml)
#   4. pytest -m "not vcan"       on this machine
#   5. the vcan-marked tests      through harness/vcan.py: natively where vcan interfaces
#                                 exist or can be created, otherwise inside User-Mode Linux
#
# Every step runs even if an earlier one failed (except after a failed set-up); the exit status
# is non-zero if any failed.  pytest's "no tests collected" (exit 5) counts as a failure.  When
# neither native vcan nor UML is available the vcan step is SKIPPED, loudly, and with CI=true
# that is a failure.
#
# Options: --no-setup (skip step 1), --no-vcan (skip step 5), --latest (every step in
# .venv-latest, the newest releases within pyproject.toml's ranges resolved today instead of
# requirements/dev.lock: how a new mypy, ruff or numpy is found before it reaches the lock;
# never in CI); further arguments go to both pytest runs (e.g. -x, -k expr).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

run_setup=1
run_vcan=1
latest=0
pytest_extra=()
for arg in "$@"; do
    case "$arg" in
        --no-setup) run_setup=0 ;;
        --no-vcan) run_vcan=0 ;;
        --latest) latest=1 ;;
        -h | --help)
            sed -n '2,21p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
            exit 0
            ;;
        *) pytest_extra+=("$arg") ;;
    esac
done
setup_args=(--vcan --js)
if [[ "$latest" == 1 ]]; then
    VENV="$ROOT/.venv-latest"
    setup_args+=(--latest)
else
    VENV="$ROOT/.venv"
fi
PY="$VENV/bin/python"

in_ci=0
[[ "${CI:-}" == "true" || "${CI:-}" == "1" ]] && in_ci=1

names=()
results=()
notes=()
failed=0
started_all=$SECONDS

record() { # record NAME RESULT NOTE
    names+=("$1")
    results+=("$2")
    notes+=("$3")
    if [[ "$2" == FAIL ]]; then failed=1; fi
}

banner() { printf '\n===== %s =====\n' "$*"; }

# run_step NAME CMD...: run CMD, record PASS or FAIL with its exit status and duration.
# Sets $step_rc.  Exit 5 from pytest ("no tests collected") is a failure, said as such.
run_step() {
    local name="$1"
    shift
    banner "$name: $*"
    local start=$SECONDS
    step_rc=0
    "$@" || step_rc=$?
    local took=$((SECONDS - start))
    if [[ "$step_rc" == 0 ]]; then
        record "$name" PASS "${took}s"
    elif [[ "$step_rc" == 5 && "$name" == pytest* ]]; then
        record "$name" FAIL "${took}s, no tests were collected (pytest exit 5)"
    else
        record "$name" FAIL "${took}s, exit status $step_rc"
    fi
}

summary() {
    banner "summary (${CI:+CI, }$((SECONDS - started_all))s in all)"
    local i
    for i in "${!names[@]}"; do
        printf '  %-6s %-14s %s\n' "${results[$i]}" "${names[$i]}" "${notes[$i]}"
    done
    if [[ "$failed" == 0 ]]; then
        printf 'scripts/test.sh: all steps passed\n'
    else
        printf 'scripts/test.sh: FAILED\n'
    fi
}

# 1. set-up
if [[ "$run_setup" == 1 ]]; then
    run_step setup bash "$ROOT/scripts/setup.sh" "${setup_args[@]}"
    if [[ "$step_rc" != 0 ]]; then
        summary
        exit 1
    fi
else
    record setup SKIP "--no-setup"
fi
if [[ ! -x "$PY" ]]; then
    echo "scripts/test.sh: $PY missing: run scripts/setup.sh ${setup_args[*]} first" >&2
    exit 1
fi

# 2.-4. lint, types, host tests
if [[ "$latest" == 1 ]]; then
    banner "versions: what --latest resolved, where it differs from requirements/dev.lock"
    "$PY" "$ROOT/scripts/locktool.py" diff || true
fi
run_step ruff "$VENV/bin/ruff" check .
run_step mypy "$VENV/bin/mypy"
run_step pytest "$PY" -m pytest -m "not vcan" ${pytest_extra[@]+"${pytest_extra[@]}"}

# 5. vcan tests through the harness
if [[ "$run_vcan" == 1 ]]; then
    banner "pytest-vcan: $PY -m harness.vcan -m vcan"
    start=$SECONDS
    rc=0
    "$PY" -m harness.vcan -- -m vcan ${pytest_extra[@]+"${pytest_extra[@]}"} || rc=$?
    took=$((SECONDS - start))
    case "$rc" in
        0) record pytest-vcan PASS "${took}s" ;;
        5) record pytest-vcan FAIL "${took}s, no vcan tests were collected (pytest exit 5)" ;;
        77)
            if [[ "$in_ci" == 1 ]]; then
                record pytest-vcan FAIL "no vcan available (see the harness's SKIPPED reason), and CI=true"
            else
                record pytest-vcan SKIP "no native vcan and no User-Mode Linux: see the harness's reason above"
            fi
            ;;
        70) record pytest-vcan FAIL "${took}s, the harness could not run the tests (exit 70)" ;;
        124) record pytest-vcan FAIL "${took}s, timed out inside UML (exit 124)" ;;
        *) record pytest-vcan FAIL "${took}s, exit status $rc" ;;
    esac
elif [[ "$in_ci" == 1 ]]; then
    record pytest-vcan FAIL "--no-vcan given, but CI=true requires the vcan tests"
else
    record pytest-vcan SKIP "--no-vcan"
fi

summary
exit "$failed"
