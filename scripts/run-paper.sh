#!/usr/bin/env bash
# Set everything up, then run the paper scenario: design the gain book for every failure
# scenario and reproduce the paper's three experiments (nominal, link 1 -> 3 cut, vehicle 3 lost).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
platoon design configs/paper.toml
platoon simulate configs/paper.toml --scenario all --runs 20 --out runs/paper/simulate
