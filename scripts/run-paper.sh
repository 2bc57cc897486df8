#!/usr/bin/env bash
# Set everything up, then run the paper scenario as a real multiprocess platoon: a Zenoh router,
# the logger, the plant and one process per vehicle (`platoon up`, lockstep, 300 steps), and the
# paper's three experiments in-process for the comparison table (nominal, link 1 -> 3 cut, vehicle 3 lost).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
platoon up configs/paper.toml --pace lockstep --steps 300 --out runs/paper/up
platoon simulate configs/paper.toml --scenario all --runs 20 --out runs/paper/simulate
