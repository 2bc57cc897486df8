#!/usr/bin/env bash
# Write requirements.lock: the exact version of every package the project and its tests install,
# resolved in a fresh virtual environment from pyproject.toml's ranges. Run it after changing a
# dependency; scripts/setup.sh and the Dockerfile install with it as pip constraints.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
"${PYTHON:-python3}" -m venv "$scratch/venv"
"$scratch/venv/bin/python" -m pip install --quiet --upgrade pip
"$scratch/venv/bin/python" -m pip install --quiet "$root[dev,sumo]"
{
  echo "# Exact versions of everything the project and its tests install (scripts/lock.sh writes it)."
  echo "# Used as pip constraints by scripts/setup.sh and the Dockerfile; pyproject.toml holds the ranges."
  "$scratch/venv/bin/python" -m pip freeze --exclude platoon-observer
} > "$root/requirements.lock"
echo "wrote $root/requirements.lock"
