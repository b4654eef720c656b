#!/usr/bin/env bash
# Installs what mmsim needs on a fresh Debian or Ubuntu machine: HDF5 and ffmpeg from the
# distribution, the Python readers the tests check files with (h5py, mcap), and Rust if absent.
set -euo pipefail
SUDO=""
[ "$(id -u)" = 0 ] || SUDO=sudo
need=""
for pkg in libhdf5-dev pkg-config ffmpeg python3-pip; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need="$need $pkg"
done
if [ -n "$need" ]; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $need
fi
python3 -c "import h5py, mcap, numpy, scipy" 2>/dev/null || python3 -m pip install -q h5py mcap numpy scipy
if ! command -v cargo >/dev/null; then
  curl -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal
  . "$HOME/.cargo/env"
fi
