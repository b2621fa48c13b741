#!/bin/sh
# The system libraries that taxpose's wheels load at import and pip cannot bring: open3d's wheel loads
# libusb-1.0.so.0, which Debian and Ubuntu ship as the package libusb-1.0-0. `make install` runs this
# first. As root with apt-get: `apt-get update` once, then install what is missing. Otherwise: one line
# naming the package and the command, and exit 1 before anything else runs (SYSTEM_DEPS=skip goes on
# without it: everything works except reading and writing PCD files).
set -eu
PKG=libusb-1.0-0
LIB=libusb-1.0.so.0

have_lib() {
    ldconfig -p 2>/dev/null | grep -q "$LIB" && return 0
    dpkg -s "$PKG" >/dev/null 2>&1 && return 0
    return 1
}

have_lib && exit 0
if [ "${SYSTEM_DEPS:-}" = skip ]; then
    echo "warning: $LIB is missing (Debian package $PKG); going on without it: PCD files cannot be read or written" >&2
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing the Debian package $PKG (open3d loads $LIB)" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$PKG" >/dev/null
    exit 0
fi
if command -v apt-get >/dev/null 2>&1; then
    hint="sudo apt-get install -y $PKG"
else
    hint="install libusb 1.0 with your system's package manager (e.g. dnf install libusb1)"
fi
echo "error: taxpose needs the system library $LIB (Debian package $PKG), which open3d loads: run '$hint', then 'make install' again (or 'make install SYSTEM_DEPS=skip' to go on without PCD support)" >&2
exit 1
