#!/usr/bin/env bash
# Installs what gridlight needs on Debian 12 beyond rustup: Mesa's Vulkan drivers (lavapipe runs the path
# tracer on the CPU when there is no GPU) and the X libraries the viewer opens windows with.
set -euo pipefail
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO=sudo
# The viewer: winit loads the X libraries at run time; its tests draw into Xvfb.
VIEWER_PKGS="xvfb xauth libx11-6 libx11-xcb1 libxext6 libxrandr2 libxi6 libxcursor1 libxinerama1 libxkbcommon-x11-0"
# Below Mesa 25 lavapipe traverses BVHs several times slower (Sponza 160x120 at 256 spp: 43 s on 25.0.7,
# unfinished after 3 min on bookworm's 22.3.6), so an installed older Mesa is upgraded, not accepted.
MESA_MIN=25
mesa_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; }
mesa_ok() {
  local v
  v=$(mesa_version)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge "$MESA_MIN~"
}
# shellcheck disable=SC2086
if mesa_ok && dpkg -s $VIEWER_PKGS >/dev/null 2>&1; then
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
# The Debian mirror this machine already uses for bookworm (deb822 sources or the one-line format), so
# backports come from the same place on any mirror.
debian_mirror() {
  local f uri
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -r "$f" ] || continue
    # The URIs of a stanza whose Suites name bookworm itself (not -security, not -backports).
    uri=$(awk 'BEGIN{RS=""; FS="\n"} /(^|\n)Suites:[^\n]*(^|[ \t])bookworm([ \t]|\n|$)/ {
            for (i = 1; i <= NF; i++) if ($i ~ /^URIs:/) { sub(/^URIs:[ \t]*/, "", $i); split($i, u, /[ \t]+/); print u[1]; exit } }' "$f")
    [ -n "$uri" ] && { echo "$uri"; return; }
  done
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -r "$f" ] || continue
    uri=$(awk '$1 == "deb" { i = 2; if ($2 ~ /^\[/) { while ($i !~ /\]$/) i++; i++ } if ($(i+1) == "bookworm") { print $i; exit } }' "$f")
    [ -n "$uri" ] && { echo "$uri"; return; }
  done
}
if ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d; then
  MIRROR=$(debian_mirror)
  if [ -z "$MIRROR" ]; then
    echo "setup.sh: no bookworm entry in /etc/apt/sources.list{,.d}: cannot tell which Debian mirror to take bookworm-backports from" >&2
    exit 1
  fi
  printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$MIRROR" \
    | $SUDO tee /etc/apt/sources.list.d/backports.sources >/dev/null
fi
$SUDO apt-get update -qq
# Mesa 25 (backports) runs BVH traversal faster than bookworm's 22.3.
$SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers >/dev/null
if ! mesa_ok; then
  echo "setup.sh: mesa-vulkan-drivers is $(mesa_version) after installing from bookworm-backports; gridlight needs Mesa $MESA_MIN or later (apt-cache policy mesa-vulkan-drivers shows what is offered)" >&2
  exit 1
fi
# shellcheck disable=SC2086
$SUDO apt-get install -y -qq $VIEWER_PKGS >/dev/null
