#!/usr/bin/env bash
# Compiles the lock files from pyproject.toml with uv, hashes included:
#   requirements/dev.txt  every extra and the dev set: what `make run`, `make test` and .ci/run install
#   requirements/run.txt  the service with its optional extras (ble, pdf, postgres, redis): the image
# Both are for CPython 3.11 on Linux, the interpreter the suite runs on, and run.txt takes
# dev.txt's versions, so the two never disagree.
#
#   requirements/lock.sh            keep every pin that still fits pyproject.toml (after editing it)
#   requirements/lock.sh --upgrade  the newest versions pyproject.toml allows
set -euo pipefail
cd "$(dirname "$0")/.."
UV=${UV:-.venv/bin/uv}
upgrade=()
case "${1:-}" in
  "") ;;
  --upgrade) upgrade=(--upgrade) ;;
  *) echo "usage: $0 [--upgrade]" >&2; exit 2 ;;
esac
common=(--quiet --generate-hashes --python-version 3.11 --python-platform linux
  --custom-compile-command "make lock")
# both are replaced together, or neither: a failed compile puts the old ones back
backup=$(mktemp -d)
cp requirements/dev.txt requirements/run.txt "$backup"/
trap 'rc=$?; [ $rc -eq 0 ] || cp "$backup"/dev.txt "$backup"/run.txt requirements/; rm -rf "$backup"' EXIT
"$UV" pip compile pyproject.toml requirements/build.in --all-extras "${upgrade[@]}" \
  "${common[@]}" -o requirements/dev.txt
"$UV" pip compile pyproject.toml requirements/build.in --extra ble --extra pdf \
  --extra postgres --extra redis --constraint requirements/dev.txt "${common[@]}" \
  -o requirements/run.txt
