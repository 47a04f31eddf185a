#!/bin/sh
# Builds (once) a Debian 13 trixie chroot holding Debian's blender package, Xvfb, xdotool, ImageMagick and
# Mesa llvmpipe, for `make gui-test`. Cached in $GUI_CHROOT (default build/gui-chroot, gitignored): a rerun
# finds the .ready stamp and returns at once. Needs root, debootstrap and Debian's archive (about 1 GB).
set -eu
ROOT=${GUI_CHROOT:-build/gui-chroot}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
PKGS="blender python3-numpy xvfb xdotool imagemagick tesseract-ocr x11-utils libgl1-mesa-dri libegl-mesa0 libglx-mesa0 mesa-utils xauth"

# The stamp holds the package list: a changed list reruns apt-get.
if [ -f "$ROOT/.ready" ] && [ "$(cat "$ROOT/.ready")" = "$PKGS" ]; then echo "gui-test: chroot $ROOT ready"; exit 0; fi
[ "$(id -u)" = 0 ] || { echo "gui-test: building the chroot needs root (debootstrap, chroot)"; exit 2; }
if ! command -v debootstrap >/dev/null; then
  command -v apt-get >/dev/null || { echo "gui-test: debootstrap is missing and there is no apt-get to install it"; exit 2; }
  echo "gui-test: installing debootstrap"
  apt-get install -y -qq debootstrap >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq debootstrap >/dev/null; }
fi
mkdir -p "$ROOT"
if [ ! -f "$ROOT/.base" ]; then
  echo "gui-test: debootstrap trixie into $ROOT (from $MIRROR)"
  nice -n 10 debootstrap --variant=minbase trixie "$ROOT" "$MIRROR"
  touch "$ROOT/.base"
fi
echo "gui-test: apt-get install $PKGS"
# A private mount namespace: /proc and /dev are bound only for this process tree and vanish with it.
unshare -m sh -ec '
  mount --bind /proc "$1/proc"; mount --bind /dev "$1/dev"; mount --bind /sys "$1/sys"
  chroot "$1" sh -ec "export DEBIAN_FRONTEND=noninteractive; apt-get update -qq; nice -n 10 apt-get install -y -qq --no-install-recommends $2 >/dev/null; apt-get clean"
' sh "$ROOT" "$PKGS"
chroot "$ROOT" blender --version | head -1
echo "$PKGS" > "$ROOT/.ready"
