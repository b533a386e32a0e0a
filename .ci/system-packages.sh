#!/usr/bin/env bash
# Install the Debian packages that some tests use, where this machine allows it
# (as root, or with password-less sudo). Otherwise say so plainly: the tests
# that need them are then skipped with that reason (never in CI, where CI=true
# makes a missing package a failure).
set -u
missing=()
for p in "$@"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = 0 ]; then SUDO=""
elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then SUDO="sudo -n"
else
  echo "ctflow: cannot install Debian packages (not root, no sudo): ${missing[*]}; tests that need them will be skipped" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
if ! $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}" >/tmp/ctflow-apt.log 2>&1; then
  $SUDO apt-get update -q >/dev/null 2>&1
  $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}" >/tmp/ctflow-apt.log 2>&1 \
    || { echo "ctflow: apt-get could not install: ${missing[*]} (see /tmp/ctflow-apt.log); tests that need them will be skipped" >&2; exit 0; }
fi
echo "ctflow: installed Debian packages: ${missing[*]}" >&2
