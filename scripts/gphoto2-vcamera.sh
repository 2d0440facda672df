#!/usr/bin/env bash
# Builds libgphoto2's virtual USB camera, so that the tethered-DSLR backend
# can be tested without a camera:
#
#   bash scripts/gphoto2-vcamera.sh [DEST]      (default target/gphoto2-vcamera)
#
# It compiles only the `vusb` port library of Debian's libgphoto2 source
# package (the same 2.5.30 as the system's libgphoto2, which loads it), with
# its PTP camera emulation made detectable (FUZZ_PTP: it then reports itself
# as a "Nikon DSC D750" on usb:001,001). A program sees the virtual camera
# when IOLIBS names DEST/iolibs, a folder holding only vusb.so; the camera
# serves the JPEG files under DEST/vcamera/DCIM (fixed at build time), one of
# which each capture returns. Needs root (deb-src and build packages) on
# Debian 12; about a minute on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
dest="$(mkdir -p "${1:-target/gphoto2-vcamera}" && cd "${1:-target/gphoto2-vcamera}" && pwd)"
if [ -f "$dest/iolibs/vusb.so" ]; then
  echo "virtual camera already built in $dest"
  exit 0
fi

export DEBIAN_FRONTEND=noninteractive
if ! apt-get source --print-uris libgphoto2 >/dev/null 2>&1; then
  sed 's/^Types: deb$/Types: deb-src/' /etc/apt/sources.list.d/debian.sources \
    >/etc/apt/sources.list.d/wedgelight-deb-src.sources
  apt-get update -qq
fi
packages=(dpkg-dev libltdl-dev libusb-1.0-0-dev pkg-config gcc make)
missing=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
apt-get source -qq libgphoto2 2>/dev/null || apt-get source libgphoto2
cd libgphoto2-*/libgphoto2_port
# The emulation answers USB detection only with FUZZ_PTP defined.
sed -i 's/^#undef FUZZ_PTP$/#define FUZZ_PTP 1/' vusb/vcamera.h
grep -q '^#define FUZZ_PTP 1$' vusb/vcamera.h
./configure -q --enable-vusb --disable-nls >configure.log 2>&1 || { tail -30 configure.log; exit 1; }
make -s -j2 -C libgphoto2_port >make.log 2>&1 || { tail -30 make.log; exit 1; }
make -s vusb.la vcameradir="$dest/vcamera" >>make.log 2>&1 || { tail -30 make.log; exit 1; }
mkdir -p "$dest/iolibs" "$dest/vcamera/DCIM/100WEDGE"
cp .libs/vusb.so "$dest/iolibs/"
echo "virtual camera built: IOLIBS=$dest/iolibs, files in $dest/vcamera/DCIM"
