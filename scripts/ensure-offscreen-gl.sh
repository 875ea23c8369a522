#!/usr/bin/env bash
# Make sure VTK can render off-screen without a display: it needs an EGL
# library with Mesa's software renderer (or OSMesa). Installs the Debian/Ubuntu
# packages when they are missing and we are root; otherwise prints the command.
# Never fails the build: without a backend, reports say which figures are missing.
set -u
have() { ldconfig -p 2>/dev/null | grep -q "$1"; }
if have 'libEGL.so.1' && have 'libEGL_mesa.so.0'; then
  exit 0
fi
if have 'libOSMesa.so'; then
  exit 0
fi
packages="libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6"
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "Installing off-screen rendering libraries: $packages"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $packages) \
    || echo "warning: could not install $packages; figures that need 3D rendering will be skipped" >&2
else
  echo "Off-screen 3D rendering needs EGL or OSMesa. Install them with:" >&2
  echo "  sudo apt-get install -y $packages" >&2
fi
exit 0
