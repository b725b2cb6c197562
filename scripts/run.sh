#!/usr/bin/env bash
# The main job on built-in defaults: the paper's Table 1 (section 5.1), reproduced by the
# Monte-Carlo study and printed next to the paper's figures. Extra arguments go to
# `homeward table1` (e.g. --strategy retrace, --json, --graphs 200).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --quiet
exec ./target/release/homeward table1 "$@"
