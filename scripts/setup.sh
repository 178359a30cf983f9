#!/usr/bin/env bash
# Installs what gridlight needs on Debian 12 beyond rustup: Mesa's Vulkan drivers (lavapipe runs the path
# tracer on the CPU when there is no GPU) and the X libraries the viewer opens windows with.
set -euo pipefail
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO=sudo
# The viewer: winit loads the X libraries at run time; its tests draw into Xvfb.
VIEWER_PKGS="xvfb xauth libx11-6 libx11-xcb1 libxext6 libxrandr2 libxi6 libxcursor1 libxinerama1 libxkbcommon-x11-0"
# shellcheck disable=SC2086
if dpkg -s mesa-vulkan-drivers $VIEWER_PKGS >/dev/null 2>&1; then
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
if ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d; then
  printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
    | $SUDO tee /etc/apt/sources.list.d/backports.sources >/dev/null
fi
$SUDO apt-get update -qq
# Mesa 25 (backports) runs BVH traversal faster than bookworm's 22.3.
$SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers >/dev/null
# shellcheck disable=SC2086
$SUDO apt-get install -y -qq $VIEWER_PKGS >/dev/null
