#!/usr/bin/env bash
# The main job on built-in defaults: the SITL demo. The fake autopilot (PX4 flavour) flies a
# mission while the SITL camera renderer streams the ground under it to `homeward run`; the
# GPS fix is cut far from home, the daemon takes over and brings it home on shortcuts, on
# visual odometry and relocalization alone; the summary is measured on the fake's ground
# truth (distance flown vs direct, error at home, takeover time). About 2 minutes.
#   bash scripts/run.sh [--flavour ardupilot] [--estimator sitl-odometry] [--json] [--keep DIR]
# The paper's Table 1 study: ./target/release/homeward table1 (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --quiet --bin homeward
export HOMEWARD_BIN="$PWD/target/release/homeward"
exec python3 sitl/homing_run.py demo "$@"
