#!/usr/bin/env bash
# The wheel as a user gets it: built from this tree, installed with its dependencies in a fresh venv, then in
# an empty folder `ctflow init ex` and the small example workflows (one of them a real scan). Fails when any step fails.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$PY" -m pip wheel -q --no-deps -w "$tmp/dist" .
"$PY" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q "$tmp"/dist/ctflow-*.whl
mkdir "$tmp/work" && cd "$tmp/work"
"$tmp/venv/bin/ctflow" init ex
"$tmp/venv/bin/ctflow" run ex/quick.toml
"$tmp/venv/bin/ctflow" run ex/from-tiff.toml
"$tmp/venv/bin/ctflow" run ex/real-i13.toml
echo "wheel check: ctflow init, quick.toml, from-tiff.toml and real-i13.toml ran from the wheel in a fresh venv"
