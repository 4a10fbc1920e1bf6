#!/usr/bin/env bash
# Refresh requirements/dev.lock, the development and test environment's lock, and the README's
# "Tested with" line that names its versions.
#
#   scripts/lock.sh                 every package to its newest release within pyproject.toml's
#                                   ranges (then run scripts/test.sh and commit both files)
#   scripts/lock.sh --keep          only what pyproject.toml's changes need, every other pin kept
#   scripts/lock.sh -P numpy        only numpy upgraded (repeatable; uv's --upgrade-package)
#
# The lock is uv's `pip compile` output: a requirements file that plain pip installs with
# --require-hashes (scripts/setup.sh does), so a machine needs uv only to refresh it. It is
# universal (one file for every platform and Python >= 3.11, fewest versions per package), and
# covers the extras test and sweep (test includes all). uv itself is pinned here and installed
# into build/uv-<version>; it reads PyPI, not this machine's pip configuration.
set -euo pipefail

UV_VERSION=0.13.15
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

upgrade=(--upgrade)
packages=()
while (($#)); do
    case "$1" in
        --keep) upgrade=(); shift ;;
        -P)
            [[ $# -ge 2 ]] || { echo "lock.sh: -P needs a package name" >&2; exit 2; }
            upgrade=()
            packages+=(--upgrade-package "$2")
            shift 2
            ;;
        -h | --help)
            sed -n '2,15p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
            exit 0
            ;;
        *) echo "lock.sh: unknown argument '$1' (try --help)" >&2; exit 2 ;;
    esac
done

TOOL="$ROOT/build/uv-$UV_VERSION"
if [[ ! -x "$TOOL/bin/uv" ]]; then
    python3 -m venv "$TOOL"
    "$TOOL/bin/python" -m pip install --quiet --disable-pip-version-check "uv==$UV_VERSION"
fi

"$TOOL/bin/uv" pip compile pyproject.toml --extra test --extra sweep \
    --universal --python-version 3.11 --fork-strategy fewest --generate-hashes \
    --custom-compile-command "scripts/lock.sh" \
    ${upgrade[@]+"${upgrade[@]}"} ${packages[@]+"${packages[@]}"} \
    --output-file requirements/dev.lock >/dev/null
python3 scripts/locktool.py write-readme
