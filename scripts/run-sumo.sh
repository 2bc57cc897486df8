#!/usr/bin/env bash
# Set everything up (SUMO included: the sumo extra), then track the paper's platoon in SUMO's
# traffic as a real multiprocess run: the plant runs SUMO in process (the leader on a drive cycle
# with a hard brake, the followers on SUMO's CACC), the vehicles keep the paper's model. Then fit
# that model to what was recorded (`platoon tune`) and run again on the fitted one, the monitor
# on (with the guessed model it rightly finds the leader's brake out of it).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
platoon up configs/sumo-cacc.toml --pace lockstep --out runs/sumo-cacc/up
platoon tune runs/sumo-cacc/up --out runs/sumo-cacc/tuned.toml --monitor
platoon up runs/sumo-cacc/tuned.toml --pace lockstep --out runs/sumo-cacc/tuned
