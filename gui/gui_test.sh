#!/bin/sh
# `make gui-test`: build (once) the Debian chroot, build the extension zip, run gui/driver.py in the chroot.
# GUI_ZIP=path uses that zip instead of `make extension`; extra arguments go to driver.py.
set -eu
ROOT=${GUI_CHROOT:-build/gui-chroot}
export GUI_CHROOT=$ROOT
sh gui/chroot.sh
if [ -n "${GUI_ZIP:-}" ]; then ZIP=$GUI_ZIP; else
  make extension
  ZIP=$(ls -t dist/detp_bake-*.zip | head -1)
fi
[ -f "$ZIP" ] || { echo "gui-test: no extension zip ($ZIP)"; exit 2; }
rm -rf "$ROOT/opt/gui-test"
mkdir -p "$ROOT/opt/gui-test/out"
cp gui/driver.py gui/startup.py "$ROOT/opt/gui-test/"
cp "$ZIP" "$ROOT/opt/gui-test/detp_bake.zip"
echo "gui-test: $ZIP in $(chroot "$ROOT" blender --version | head -1), in $ROOT"
rc=0
# A private mount namespace: the binds vanish when the test ends, whatever way it ends.
unshare -m sh -c '
  mount --bind /proc "$1/proc"; mount --bind /dev "$1/dev"; mount --bind /sys "$1/sys"
  mount -t tmpfs tmpfs "$1/dev/shm" 2>/dev/null || true
  shift; root=$1; shift
  exec chroot "$root" python3 /opt/gui-test/driver.py --zip /opt/gui-test/detp_bake.zip \
    --shots /opt/gui-test/out "$@"
' sh "$ROOT" "$ROOT" "$@" || rc=$?
mkdir -p build/gui-out
rm -rf build/gui-out; cp -r "$ROOT"/opt/gui-test/out build/gui-out 2>/dev/null || true
echo "gui-test: screenshots in build/gui-out/ (exit $rc)"
exit $rc
