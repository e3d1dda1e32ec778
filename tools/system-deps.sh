#!/usr/bin/env bash
# The system packages the test suite needs (Debian/Ubuntu), installed when they are missing:
#   xvfb + xdotool: a real pynput listener on a virtual screen, receiving the clicker's keys;
#   imagemagick + the xcb libraries: the GUI on Qt's xcb platform under Xvfb, and its screenshot;
#   chromium: the ingest server's dashboard in a real headless browser (tests/test_dashboard.py).
# As root (or with passwordless sudo) it runs apt-get; otherwise it stops with the one command to run.
set -euo pipefail
packages=(xvfb xdotool imagemagick libxcb-cursor0 libxkbcommon-x11-0 libegl1 libxcb-icccm4 libxcb-keysyms1 chromium)
need=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
[ ${#need[@]} -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null 2>&1; then
  echo "system-deps: not a Debian/Ubuntu system; install the equivalents of: ${need[*]}" >&2
  exit 1
fi
if [ "$(id -u)" -eq 0 ]; then
  sudo=()
elif sudo -n true 2>/dev/null; then
  sudo=(sudo)
else
  echo "system-deps: missing system packages; run this once, then make test again:" >&2
  echo "  sudo apt-get install -y ${need[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
"${sudo[@]}" apt-get update -qq
"${sudo[@]}" apt-get install -y -qq "${need[@]}"
