#!/usr/bin/env bash
# Idempotent set-up of everything Homeward needs on a fresh Debian 12 machine:
# Debian packages, the Python packages of the SITL fakes, cargo tools. Safe to run again.
# Called by scripts/run.sh and scripts/test.sh; HOMEWARD_SKIP_SETUP=1 skips it.
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '[setup] %s\n' "$*" >&2; }

if [ "${HOMEWARD_SKIP_SETUP:-0}" = 1 ]; then
  log "skipped (HOMEWARD_SKIP_SETUP=1)"
  exit 0
fi

SUDO=""
if [ "$(id -u)" != 0 ] && command -v sudo >/dev/null 2>&1; then SUDO=sudo; fi

# --- Debian packages -------------------------------------------------------------------
# Build tools for crates with C parts, Python for the SITL fakes, and for vision the OpenCV
# 4.6 development files plus clang / libclang (the opencv crate generates its bindings with
# libclang at build time). About 2 min and ~500 MB the first time. Chromium: the headless
# browser of the HTML report's test (tests/python/test_html_report.py).
# GStreamer's base plugins (tcpclientsrc, rawvideoparse, appsink): the camera device path's test
# (tests/sitl/test_camera_device.py; libopencv's videoio only recommends them).
APT_PACKAGES=(build-essential pkg-config python3 python3-pip python3-venv libopencv-dev clang libclang-dev chromium
  gstreamer1.0-plugins-base)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# python3/pip may come from elsewhere (pyenv): only install what is really absent.
if command -v python3 >/dev/null 2>&1 && python3 -m pip --version >/dev/null 2>&1; then
  filtered=()
  for p in "${missing[@]}"; do
    case "$p" in python3|python3-pip|python3-venv) ;; *) filtered+=("$p");; esac
  done
  missing=("${filtered[@]+"${filtered[@]}"}")
fi
if command -v cc >/dev/null 2>&1 && command -v pkg-config >/dev/null 2>&1; then
  filtered=()
  for p in "${missing[@]+"${missing[@]}"}"; do
    case "$p" in build-essential|pkg-config) ;; *) filtered+=("$p");; esac
  done
  missing=("${filtered[@]+"${filtered[@]}"}")
fi
if [ "${#missing[@]}" -gt 0 ]; then
  log "apt-get install ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# --- Rust toolchain ----------------------------------------------------------------------
if ! command -v cargo >/dev/null 2>&1; then
  log "cargo not found: this machine needs a Rust toolchain (rustup's stable, 1.85 or newer)"
  exit 1
fi

# --- Python packages for the SITL fakes and their tests ---------------------------------
PY=python3
req_files=()
for f in sitl/requirements.txt sitl/requirements-camera.txt; do
  [ -f "$f" ] && req_files+=(-r "$f")
done
if [ "${#req_files[@]}" -gt 0 ]; then
  stamp=target/.setup-python.stamp
  sum=$(cat sitl/requirements*.txt 2>/dev/null | sha256sum | cut -d' ' -f1)
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$sum" ]; then
    log "pip install ${req_files[*]}"
    if ! $PY -m pip install -q --disable-pip-version-check "${req_files[@]}" 2>/tmp/homeward-pip.err; then
      if grep -q externally-managed /tmp/homeward-pip.err; then
        $PY -m pip install -q --disable-pip-version-check --break-system-packages "${req_files[@]}"
      else
        cat /tmp/homeward-pip.err >&2
        exit 1
      fi
    fi
    mkdir -p target && echo "$sum" >"$stamp"
  fi
fi

# --- maturin: builds the Python package's wheel (python/, scripts/test.sh) -------------
if ! $PY -m maturin --version >/dev/null 2>&1; then
  log "pip install maturin numpy"
  if ! $PY -m pip install -q --disable-pip-version-check "maturin>=1.5,<2" numpy 2>/tmp/homeward-pip.err; then
    if grep -q externally-managed /tmp/homeward-pip.err; then
      $PY -m pip install -q --disable-pip-version-check --break-system-packages "maturin>=1.5,<2" numpy
    else
      cat /tmp/homeward-pip.err >&2
      exit 1
    fi
  fi
fi

# --- cargo tools -------------------------------------------------------------------------
if ! cargo nextest --version >/dev/null 2>&1; then
  log "cargo install cargo-nextest (once; a few minutes)"
  cargo install --locked cargo-nextest >/dev/null 2>&1 || log "cargo-nextest unavailable: tests will use cargo test"
fi
log "ok"
