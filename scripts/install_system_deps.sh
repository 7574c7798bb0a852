#!/usr/bin/env bash
# Debian packages for headless MuJoCo rendering (EGL, with OSMesa as a fallback), ffmpeg for
# videos, and chromium, in which tests/test_report_browser.py opens the benchmark's report.html
# (headless, over the DevTools protocol; the first time ~30 s, a ~110 MB download, ~390 MB on
# disk). Installs only what is missing, so repeated `make` runs cost nothing.
set -euo pipefail
PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 ffmpeg chromium)
missing=()
for pkg in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing Debian packages: ${missing[*]}"
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
