#!/usr/bin/env bash
# Upgrades the lock to the newest versions pyproject.toml allows, runs the whole suite on a
# fresh environment installed from it, and commits the lock only if the suite passes.
# It runs only on a clean work tree, so what is tested and committed is what is checked in;
# the browser, PDF and server tests may not skip (as in CI). On any failure, or an
# interrupt, the previous lock is put back; the failing run's log is kept.
set -euo pipefail
cd "$(dirname "$0")/.."
locks=(requirements/dev.txt requirements/run.txt)
if [ -n "$(git status --porcelain)" ]; then
  echo "the work tree has uncommitted or untracked changes: commit or remove them first" >&2
  git status --short >&2
  exit 2
fi
restore() {
  git checkout HEAD -- "${locks[@]}"
  rm -rf .venv-upgrade
}
trap 'restore; echo "interrupted: the previous lock is restored" >&2; exit 130' INT TERM
trap 'rc=$?; if [ $rc -ne 0 ]; then restore; echo "failed: the previous lock is restored" >&2; fi' EXIT
requirements/lock.sh --upgrade
if git diff --quiet HEAD -- "${locks[@]}"; then
  echo "the lock is already at the newest allowed versions"
  exit 0
fi
# name==version lines that changed; a change of hashes only (a new wheel) is said as such
changes=$(git diff -U0 HEAD -- requirements/dev.txt | grep -E '^[-+][A-Za-z0-9_.-]+==' \
  | sed -E 's/^([-+])([^ ;\\]+).*/\1\2/' | tr '\n' ' ' || true)
changes=${changes:-"no version changed; hashes or comments did"}
missing=$(make -s --no-print-directory missing-packages)
if [ -n "$missing" ]; then
  echo "install these Debian packages first, so that no test skips: $missing" >&2
  exit 2
fi
log=artifacts/lock-upgrade.log
mkdir -p artifacts
echo "upgraded: $changes"
echo "running the suite on a fresh .venv-upgrade (log: $log)"
rm -rf .venv-upgrade
if ! CARDIOPACE_REQUIRE_BROWSER=1 CARDIOPACE_REQUIRE_SERVERS=1 \
  make test VENV=.venv-upgrade >"$log" 2>&1; then
  tail -n 20 "$log"
  echo "the suite failed on the upgraded lock (log: $log)" >&2
  exit 1
fi
tail -n 1 "$log"
git commit -m "Lock: upgrade to the newest allowed versions; the suite passed" \
  -m "$changes" -- "${locks[@]}"
rm -rf .venv-upgrade
