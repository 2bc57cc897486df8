#!/usr/bin/env bash
# Set everything up, then run the paper scenario as a real multiprocess platoon: a Zenoh router, the
# logger, the plant and one process per vehicle (`platoon up`, lockstep), first as designed, then
# with the paper's two failures played for real (link 1 -> 3 cut at step 100, vehicle 3 killed at
# step 200), and finally the in-process table of the three experiments beside the paper's rho.
# Every run's bus is closed (the default, [security] mode = "auth"): a password per role, written
# into the run's secrets/, and access control per key at the router.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
echo "security: auth (a password per role and access control per key; see docs/security.md)" >&2
platoon up configs/paper.toml --pace lockstep --steps 300 --out runs/paper/up
platoon up configs/paper.toml --steps 400 --scenario configs/scenarios/paper-link-1-3.toml --out runs/paper/link-1-3
platoon up configs/paper.toml --steps 400 --scenario configs/scenarios/paper-node-3.toml --out runs/paper/node-3
platoon simulate configs/paper.toml --scenario all --runs 20 --out runs/paper/simulate
