#!/usr/bin/env bash
# Upgrades the lock to the newest versions pyproject.toml allows, runs the whole suite on a
# fresh environment installed from it, and commits the lock only if the suite passes.
# On a failure the previous lock is put back and the failing run's log is kept.
set -euo pipefail
cd "$(dirname "$0")/.."
locks=(requirements/dev.txt requirements/run.txt)
if ! git diff --quiet HEAD -- "${locks[@]}"; then
  echo "requirements/: the lock files have uncommitted changes; commit or restore them first" >&2
  exit 2
fi
requirements/lock.sh --upgrade
if git diff --quiet HEAD -- "${locks[@]}"; then
  echo "the lock is already at the newest allowed versions"
  exit 0
fi
changes=$(git diff -U0 HEAD -- requirements/dev.txt | grep -E '^[-+][A-Za-z0-9_.-]+==' \
  | sed -E 's/^([-+])([^ ;\\]+).*/\1\2/' | sort -t= -k1,1 | tr '\n' ' ')
log=artifacts/lock-upgrade.log
mkdir -p artifacts
echo "upgraded: $changes"
echo "running the suite on a fresh .venv-upgrade (log: $log)"
rm -rf .venv-upgrade
if make test VENV=.venv-upgrade >"$log" 2>&1; then
  tail -n 1 "$log"
  git commit -m "Lock: upgrade to the newest allowed versions; the suite passed" \
    -m "$changes" -- "${locks[@]}"
  rm -rf .venv-upgrade
else
  tail -n 20 "$log"
  git checkout HEAD -- "${locks[@]}"
  echo "the suite failed on the upgraded lock: the previous lock is restored (log: $log)" >&2
  exit 1
fi
