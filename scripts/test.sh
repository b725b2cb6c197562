#!/usr/bin/env bash
# Runs every test: formatting, clippy (warnings are errors), the Rust unit, property and
# integration tests, and the Python SITL tests. Does its own set-up first.
set -euo pipefail
cd "$(dirname "$0")/.."
# Each stage's header says when it started (seconds since this script began), so that a CI
# log shows where the time goes (issue 10: CI under 30 minutes).
stage() { echo "== $* [${SECONDS} s]"; }
stage "set-up"
bash scripts/setup.sh

stage "cargo fmt --check"
cargo fmt --all -- --check

stage "Rust tests"
# Property tests explore new random cases on every local run; in CI they use a fixed seed so
# that a landing never hangs on a rare draw (a counterexample found locally becomes a named
# regression test: see tests/planner_degenerate.rs).
if [ "${CI:-}" = true ] && [ -z "${PROPTEST_RNG_SEED:-}" ]; then
  export PROPTEST_RNG_SEED=20261213
fi
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --no-fail-fast --cargo-quiet
  cargo test --quiet --doc
else
  cargo test --no-fail-fast
fi

# The binary the integration tests use (same features as the test build above: building
# `--bin homeward` alone would unify features without the dev-dependencies and recompile).
cargo build --quiet --profile test --tests

stage "cargo clippy --all-targets -- -D warnings, and the Python wheel: in the background"
# Neither needs real time, and the SITL flights below leave most of the two cores idle (load
# average 0.4-0.8 during the fakes, 2026-12-25): both run beside them under SCHED_IDLE
# (`chrt --idle`: the CPU no other task wants, so they take nothing from the flights'
# real-time processes), which takes their 4 minutes off the run. Their output and verdict
# come after the flights. Clippy is in the test profile, so that build scripts (and the
# OpenCV bindings) are those of the tests. The wheel: the dev profile, which has the test
# profile's settings (Cargo.toml), so that the dependencies built for the tests are reused
# (OpenCV's bindings above all): a release build takes 4.4 min (the test profile itself cannot
# be used: maturin's `cargo rustc` would make a test harness of it). Users build the release
# wheel (the README's "Python package").
idle=(nice -n 19)
if chrt --idle 0 true 2>/dev/null; then idle=(chrt --idle 0); fi
background_log=target/test-background.log
rm -f target/wheels/homeward-*.whl
setsid "${idle[@]}" bash -c '
  set -euo pipefail
  cargo clippy --quiet --profile test --all-targets -- -D warnings
  python3 -m maturin build --quiet --profile dev --strip --compatibility linux -m python/Cargo.toml -o target/wheels
' >"$background_log" 2>&1 &
background_pid=$!
# A failing stage ends this script: its background job goes with it.
trap 'kill -- -"$background_pid" 2>/dev/null || true' EXIT

stage "Python SITL tests (fakes, and the daemon against them)"
export HOMEWARD_BIN="$PWD/target/debug/homeward"
if ls tests/sitl/test_*.py >/dev/null 2>&1; then
  # Exit code 5 means "no tests collected", which is a failure of this script too.
  # The fakes three at a time (pytest-xdist): their runs are real time and mostly wait, but
  # four at a time on two cores failed CI by load alone twice (a relief flight's estimate
  # error, 2026-12-17; a restart flight's failsafe timing, 2026-12-22): real-time SITL under
  # load, until issue 15's lockstep clock. The systemd unit is checked with systemd-analyze
  # where it is installed.
  real=(tests/sitl/test_real_px4.py tests/sitl/test_real_ardupilot.py)
  relief=(tests/sitl/test_daemon_relief.py)
  device=(tests/sitl/test_camera_device.py)
  python3 -m pytest -q -n 3 --dist loadgroup tests/sitl "${real[@]/#/--ignore=}" "${relief[@]/#/--ignore=}" \
    "${device[@]/#/--ignore=}"
  # The relief flights one at a time: their renderer is the heaviest of the fakes (parallax
  # and relief), and their bound on the estimate's error (2.5 m; 0.6 m idle) failed CI among
  # four flights on two cores (2.63 m, CI of 2026-12-17); two at a time it failed 3 of 3 local
  # runs on 2026-12-22 (2.69, 2.72 m; touchdown 3.4 m with the build before session 14),
  # one at a time it passed (146 s instead of 91). Real-time SITL under load: issue 15's
  # lockstep clock is the cure; until then the load is kept to what the bound was measured with.
  stage "Python SITL tests: relief flights"
  python3 -m pytest -q "${relief[@]}"
  # The camera device path alone (about a minute): its frames are stamped on arrival, so
  # every delay of a loaded machine is in them (among three flights: 0 fixes; with two CPU
  # hogs: 4.9 m from home, 2026-12-22; docs/vision.md, "A real camera device").
  stage "Python SITL tests: the camera device path"
  python3 -m pytest -q "${device[@]}"
  # Then the real autopilots (each skips with its reason where absent), one PX4 and one
  # ArduPilot flight at a time and nothing else: a real SITL cannot be slowed down with the
  # machine, and among four flights on two cores the daemon's estimates reached PX4 440 ms
  # old, past EKF2's delay horizon (CI of 2026-12-17). Same wall time: they were the longest
  # group anyway (about 9 min against 6 for all the fakes).
  stage "Python SITL tests: the real autopilots"
  python3 -m pytest -q -n 2 --dist loadgroup "${real[@]}"
else
  echo "no Python tests"
fi
stage "cargo clippy and the Python wheel (in the background since the flights began)"
background_ok=true
wait "$background_pid" || background_ok=false
trap - EXIT
cat "$background_log"
if ! $background_ok; then
  echo "cargo clippy (warnings are errors) or the wheel's build failed: above" >&2
  exit 1
fi

stage "Python package (one abi3 wheel by maturin) and homeward inspect"
# The wheel built in the background above, installed into this Python, then tested against
# the CLI.
python3 -m pip install -q --disable-pip-version-check --force-reinstall --no-deps target/wheels/homeward-*.whl 2>/tmp/homeward-pip.err \
  || { grep -q externally-managed /tmp/homeward-pip.err && python3 -m pip install -q --disable-pip-version-check --break-system-packages --force-reinstall --no-deps target/wheels/homeward-*.whl; } \
  || { cat /tmp/homeward-pip.err >&2; exit 1; }
python3 -m pytest -q tests/python
stage "all tests passed"
