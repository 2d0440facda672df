#!/usr/bin/env bash
# Screenshots of every kiosk screen for docs/kiosk.md and the README, taken under Xvfb: the
# kiosk walks itself through the flow on simulated hardware (--tour) and
# saves each screen as it is reached.
#
#   bash scripts/screenshots.sh [OUT_DIR]     (default docs/images/kiosk)
#
# Needs xvfb and xauth (apt-get install xvfb xauth).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-docs/images/kiosk}"
mkdir -p "$out"
cargo build --locked
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$work/run}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
timeout 600 xvfb-run -a -s "-screen 0 1280x800x24" \
  target/debug/wedgelight kiosk --dir "$work/kiosk" --windowed --tour "$out"
ls -l "$out"
