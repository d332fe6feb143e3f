#!/usr/bin/env bash
# Installs the system packages nebula3d builds and runs with on Debian/Ubuntu:
# HDF5 and cfitsio (linked through pkg-config) and PoCL, an OpenCL driver that runs
# the kernels on the CPU (opencl3 loads libOpenCL.so.1 at run time; a GPU vendor's
# driver works as well). Uses sudo when not root; does nothing when all are present.
set -euo pipefail
pkgs=(libhdf5-dev libcfitsio-dev pkg-config pocl-opencl-icd ocl-icd-libopencl1 clinfo)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
echo "installed: ${missing[*]}"
