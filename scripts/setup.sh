#!/usr/bin/env bash
# Installs everything ptpdata needs on a fresh Debian 12 machine. Safe to re-run: each step checks
# first and does nothing when it is already done.
#   - apt: libhdf5-dev (robomimic HDF5 through the system libhdf5), pkg-config, a C compiler
#   - .venv/: the project-local Python with h5py, numpy and pyarrow (test oracles, bench reference)
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libhdf5-dev pkg-config build-essential python3-venv)
PY_PACKAGES=("numpy==2.3.5" "h5py==3.16.0" "pyarrow==26.0.1")

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# python3-venv is only needed when the interpreter lacks venv (pyenv builds have it).
if [ ${#missing[@]} -gt 0 ] && python3 -c 'import venv, ensurepip' 2>/dev/null; then
  filtered=(); for p in "${missing[@]}"; do [ "$p" = python3-venv ] || filtered+=("$p"); done
  missing=("${filtered[@]+"${filtered[@]}"}")
fi
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing apt packages: ${missing[*]}" >&2
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found; install Rust (https://rustup.rs) and re-run" >&2
  exit 2
fi

stamp=".venv/.ptpdata-$(printf '%s ' "${PY_PACKAGES[@]}" | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "setup: creating .venv with ${PY_PACKAGES[*]}" >&2
  [ -x .venv/bin/python ] || python3 -m venv .venv
  .venv/bin/python -m pip install -q --disable-pip-version-check "${PY_PACKAGES[@]}" >&2
  rm -f .venv/.ptpdata-*; touch "$stamp"
fi
echo "setup: ok" >&2
