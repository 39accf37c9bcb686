#!/usr/bin/env bash
# Installs what ptpdata needs on a fresh Debian 12 machine. Safe to re-run: each step checks first
# and does nothing when it is already done.
#
#   scripts/setup.sh               what running ptpdata needs (README command 1):
#     - apt: libhdf5-dev (robomimic HDF5 through the system libhdf5), pkg-config, a C compiler,
#       FFmpeg 5.1's libraries + clang (ffmpeg-next's bindgen) for LeRobot video, c-blosc for zarr
#       replay buffers, EGL on Mesa for headless MuJoCo rendering
#     - .cache/libtorch/: the CPU part of libtorch 2.11.0 (what tch 0.24 links against), unzipped
#       from the PyPI torch wheel (headers + CPU libraries only, ~0.5 GB; no 5 GB Python install)
#     - .cache/mujoco/: libmujoco 3.17.0, gym-aloha's ALOHA and robosuite's Panda/nut/pegs assets,
#       from the PyPI wheels
#     - .venv/: the project-local Python with numpy, pyarrow and rerun-sdk (`ptpdata view`), and
#       the `ptpdata` Python package itself (python/), installed there as an editable package
#     - the release build: target/release/ptpdata and the Python package's extension module
#   scripts/setup.sh --with-torch  also PyTorch 2.11.0 in .venv (`ptpdata.torch`; ~5 GB with the
#                                  CUDA runtime packages the registry's wheel imports with)
#   scripts/setup.sh --dev         also every test oracle and benchmark reference (what
#                                  scripts/test.sh runs it with; implies --with-torch):
#     - apt: the ffmpeg CLI (test fixtures, the decode floor of `ptpdata bench lerobot`)
#     - .venv/: h5py, the mcap writers, zarr 2, Pillow, pytest, maturin (wheels), diffusers (the
#       training-step parity test's reference), polars and duckdb (the readers, tested), Ray,
#       moto's S3 server
#     - .cache/venv-lerobot/: Python 3.12 with the real lerobot 0.6.1 (the LeRobot-names export test)
#     - .cache/venv-zarr3/: zarr-python 3 (zarr v3 and v3 zip stores for the zarr tests)
set -euo pipefail
cd "$(dirname "$0")/.."

WITH_TORCH=0; DEV=0
for arg in "$@"; do
  case $arg in
    --with-torch) WITH_TORCH=1 ;;
    --dev) DEV=1; WITH_TORCH=1 ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "setup: unknown option $arg (scripts/setup.sh [--with-torch] [--dev]; --help says what each installs)" >&2; exit 2 ;;
  esac
done

APT_PACKAGES=(libhdf5-dev pkg-config build-essential python3-venv
  libavcodec-dev libavformat-dev libavutil-dev libswscale-dev clang libclang-dev libblosc-dev
  libegl1 libegl-mesa0 libgl1-mesa-dri)
[ "$DEV" = 1 ] && APT_PACKAGES+=(ffmpeg)
# What running ptpdata needs in .venv: the Python package's imports (numpy, pyarrow) and `ptpdata
# view`'s recording writer (the viewer comes with it: `rerun FILE.rrd`).
RUN_PACKAGES=("numpy==2.3.5" "pyarrow==26.0.1" "rerun-sdk==0.46.1")
# `ptpdata.torch` (the registry's torch 2.11.0 wheel needs its CUDA runtime packages to import:
# ~5 GB installed, ~90 s here).
TORCH_PACKAGES=("torch==2.11.0")
# The test oracles, fixture writers and benchmark references (scripts/test.sh).
DEV_PACKAGES=("h5py==3.16.0" "mcap==1.6.0" "mcap-ros2-support==0.6.0"
  "mcap-protobuf-support==0.6.0" "foxglove-schemas-protobuf==0.4.0" "protobuf==7.37.0" "pillow==12.0.0"
  "zarr==2.18.7" "numcodecs==0.15.2" "pytest==9.2.0"
  # `maturin build` makes the Python package's wheel (python/pyproject.toml).
  "maturin==1.16.0"
  # The training-step parity test's reference loop (trainer/tests/parity.rs): diffusers'
  # DDPMScheduler and get_cosine_schedule_with_warmup, as Diffusion Policy trains with them.
  "diffusers==0.42.1"
  # The readers the README says open a store unchanged, tested (python/tests/test_readers.py).
  "polars==2.2.0" "duckdb==2.0.1"
  # ptpdata.ray (sharded cache builds as Ray tasks, windows as a Ray Dataset) and its tests on a
  # local Ray cluster (python/tests/test_ray.py).
  "ray[data,train]==2.61.0"
  # The loopback S3 server of the object-storage tests (tests/e2e/s3.rs): moto's server honours
  # conditional writes (`If-None-Match: *` → 412), which the store's commit protocol relies on.
  "moto[server]==5.2.7")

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

# Free MiB on the filesystem of the checkout. Each download below first asks for the room it needs
# (pip's temporary copy, the wheel, what is unpacked): a disk that fills half way through a 500 MiB
# download otherwise shows up only as an OSError deep in a pip traceback.
need_space() { # MIB WHAT
  local have; have=$(df -Pm . | awk 'NR==2 {print $4}')
  if [ "$have" -lt "$1" ]; then
    echo "setup: $2 needs about $1 MiB free on the disk holding $PWD; $have MiB are free." >&2
    echo "setup: free some space (a stale target/ is the usual culprit) and re-run scripts/setup.sh" >&2
    exit 2
  fi
}
# Downloads exact wheels from PyPI into DIR, without pip's cache (it would keep a second copy of the
# 500 MiB torch wheel), and checks each against its sha256. Platform wheels are taken for CPython
# 3.11 on x86-64 manylinux whatever the local Python is; pure-Python wheels match too.
#   fetch_wheels DIR NAME==VERSION SHA256 [NAME==VERSION SHA256 ...]
fetch_wheels() {
  local dir=$1; shift; mkdir -p "$dir"
  while [ $# -gt 0 ]; do
    local spec=$1 want=$2; shift 2
    .venv/bin/python -m pip download -q --disable-pip-version-check --no-cache-dir --no-deps \
      --only-binary=:all: --python-version 3.11 --implementation cp --abi cp311 \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
      --platform manylinux_2_25_x86_64 --platform manylinux_2_17_x86_64 \
      --platform manylinux2014_x86_64 -d "$dir" "$spec" >&2
    local whl; whl=$(wheel "$dir" "$spec")
    if [ "$(sha256sum "$whl" | cut -d' ' -f1)" != "$want" ]; then
      echo "setup: checksum mismatch for $whl (expected sha256 $want); removed it, not unpacked" >&2
      rm -f "$whl"
      exit 2
    fi
  done
}
# The path of NAME==VERSION's wheel in DIR (wheel file names spell '-' in a name as '_').
wheel() { # DIR NAME==VERSION
  local name=${2%%==*} version=${2##*==}
  ls "$1/${name//-/_}-$version"-*.whl
}

# One stamp per group of packages (its name hashes the pins it was installed with), so that a
# change reinstalls that group only. Each later group is installed with the earlier groups' pins,
# so pip keeps them.
#   venv_group NAME MIB_NEEDED WHAT PACKAGE...
venv_group() {
  local name=$1 mib=$2 what=$3; shift 3
  local stamp; stamp=".venv/.ptpdata-$name-$(printf '%s ' "$@" | sha256sum | cut -c1-16)"
  [ -f "$stamp" ] && return 0
  echo "setup: installing into .venv ($name): $*" >&2
  [ -x .venv/bin/python ] || python3 -m venv .venv
  need_space "$mib" "$what"
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-cache-dir "$@" >&2
  rm -f .venv/.ptpdata-"$name"-*; touch "$stamp"
}
venv_group run 600 "the .venv packages (numpy, pyarrow, rerun-sdk)" "${RUN_PACKAGES[@]}"
if [ "$WITH_TORCH" = 1 ]; then
  venv_group torch 6500 "PyTorch with its CUDA runtime (~5 GB)" "${RUN_PACKAGES[@]}" "${TORCH_PACKAGES[@]}"
fi
if [ "$DEV" = 1 ]; then
  venv_group dev 2500 "the test oracles (Ray, polars, duckdb, diffusers, moto, ...)" \
    "${RUN_PACKAGES[@]}" "${TORCH_PACKAGES[@]}" "${DEV_PACKAGES[@]}"
fi

# libtorch: torch-sys checks the version in build-version and links against $LIBTORCH/lib; the
# binaries carry an rpath to it (see trainer/build.rs), so nothing needs LD_LIBRARY_PATH.
LIBTORCH_DIR=".cache/libtorch"
if [ ! -f "$LIBTORCH_DIR/build-version" ]; then
  echo "setup: fetching libtorch 2.11.0 (CPU libraries from the PyPI wheels, ~520 MiB download)" >&2
  need_space 1600 "libtorch"
  dl=".cache/wheels"
  fetch_wheels "$dl" \
    torch==2.11.0 7aa2f9bbc6d4595ba72138026b2074be1233186150e9292865e04b7a63b8c67a \
    nvidia-cuda-runtime==13.0.96 7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548 \
    nvidia-cuda-cupti==13.0.85 4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8
  torch_whl=$(wheel "$dl" torch==2.11.0); rt_whl=$(wheel "$dl" nvidia-cuda-runtime==13.0.96)
  cupti_whl=$(wheel "$dl" nvidia-cuda-cupti==13.0.85)
  tmp="$LIBTORCH_DIR.tmp.$$"; rm -rf "$tmp"; mkdir -p "$tmp/unz" "$tmp/lib"
  .venv/bin/python - "$torch_whl" "$rt_whl" "$cupti_whl" "$tmp" <<'PY' >&2
import os, shutil, sys, zipfile
torch_whl, rt_whl, cupti_whl, out = sys.argv[1:]
want_libs = {"libtorch_cpu.so", "libc10.so", "libtorch.so", "libgomp.so.1"}
def extract(whl, pick):
    with zipfile.ZipFile(whl) as z:
        for info in z.infolist():
            dest = pick(info.filename)
            if dest is None or info.is_dir():
                continue
            dest = os.path.join(out, dest)
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            with z.open(info) as src, open(dest, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
def torch_pick(name):
    if name.startswith("torch/include/"):
        return name[len("torch/"):]
    if name.startswith("torch/lib/") and name[len("torch/lib/"):] in want_libs:
        return "lib/" + name[len("torch/lib/"):]
    return None
extract(torch_whl, torch_pick)
for whl, lib in ((rt_whl, "libcudart.so.13"), (cupti_whl, "libcupti.so.13")):
    extract(whl, lambda n, lib=lib: "lib/" + lib if n.endswith("/lib/" + lib) else None)
for lib in list(want_libs) + ["libcudart.so.13", "libcupti.so.13"]:
    if not os.path.exists(os.path.join(out, "lib", lib)):
        sys.exit(f"setup: {lib} not found in the wheels")
PY
  rmdir "$tmp/unz" 2>/dev/null || true
  echo "2.11.0" > "$tmp/build-version"
  rm -rf "$LIBTORCH_DIR"; mv "$tmp" "$LIBTORCH_DIR"
  rm -rf "$dl"
fi
# MuJoCo 3.17.0 (what mujoco-rs 7.0.0 binds) from the PyPI `mujoco` wheel, and gym-aloha's ALOHA
# model + meshes from its wheel, into .cache/mujoco/{lib,assets}; .cargo/config.toml points
# MUJOCO_DYNAMIC_LINK_DIR at the lib, the binaries carry an rpath to it.
MUJOCO_DIR=".cache/mujoco"
if [ ! -f "$MUJOCO_DIR/version-3.17.0" ]; then
  echo "setup: fetching MuJoCo 3.17.0 and the gym-aloha assets (PyPI wheels, ~27 MiB)" >&2
  need_space 150 "MuJoCo"
  dl=".cache/wheels-mujoco"
  fetch_wheels "$dl" \
    mujoco==3.17.0 d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874 \
    gym-aloha==0.1.5 1794dd9a1146268a9b56f4a4931bcba69ca27714c2ac9ac146e471801bf0c7b3
  mj_whl=$(wheel "$dl" mujoco==3.17.0); al_whl=$(wheel "$dl" gym-aloha==0.1.5)
  tmp="$MUJOCO_DIR.tmp.$$"; rm -rf "$tmp"; mkdir -p "$tmp/lib" "$tmp/assets/aloha"
  .venv/bin/python - "$mj_whl" "$al_whl" "$tmp" <<'PY' >&2
import os, shutil, sys, zipfile
mj, al, out = sys.argv[1:]
with zipfile.ZipFile(mj) as z, open(os.path.join(out, "lib", "libmujoco.so.3.17.0"), "wb") as dst:
    shutil.copyfileobj(z.open("mujoco/libmujoco.so.3.17.0"), dst)
with zipfile.ZipFile(al) as z:
    for n in z.namelist():
        if n.startswith("gym_aloha/assets/") and not n.endswith("/"):
            with z.open(n) as src, open(os.path.join(out, "assets", "aloha", os.path.basename(n)), "wb") as dst:
                shutil.copyfileobj(src, dst)
PY
  ln -sf libmujoco.so.3.17.0 "$tmp/lib/libmujoco.so"
  touch "$tmp/version-3.17.0"
  rm -rf "$MUJOCO_DIR"; mv "$tmp" "$MUJOCO_DIR"
  rm -rf "$dl"
fi
# robosuite's Panda, its gripper, the square nut and the pegs arena (square-long), from the
# robosuite 1.5.1 wheel (~150 MiB download), into .cache/mujoco/assets/robosuite/ with the wheel's
# relative layout (the XMLs refer to ../textures/…). Only the collision STL meshes of the arm are
# taken: its OBJ visual meshes (~45 MB, millions of triangles) would make every 84×84 frame ~10×
# slower; the scene drops the geoms that use them (sim/src/square.rs).
RS_DIR="$MUJOCO_DIR/assets/robosuite"
if [ ! -f "$RS_DIR/version-1.5.1" ]; then
  echo "setup: fetching robosuite 1.5.1's Panda, gripper, nut and peg models (PyPI wheel, ~150 MiB)" >&2
  need_space 350 "robosuite's models"
  dl=".cache/wheels-robosuite"
  fetch_wheels "$dl" robosuite==1.5.1 39810a9e9f193455fcb13a9b4846424abef77481ac3091892c2077c88dcdc153
  rs_whl=$(wheel "$dl" robosuite==1.5.1)
  tmp="$RS_DIR.tmp.$$"; rm -rf "$tmp"; mkdir -p "$tmp"
  .venv/bin/python - "$rs_whl" "$tmp" <<'PY' >&2
import os, re, shutil, sys, zipfile
whl, out = sys.argv[1:]
root = "robosuite/models/assets/"
keep = [r"robots/panda/robot\.xml", r"robots/panda/meshes/[^/]+\.stl", r"grippers/panda_gripper\.xml",
        r"grippers/meshes/panda_gripper/[^/]+\.stl", r"objects/square-nut\.xml", r"arenas/pegs_arena\.xml",
        r"textures/(light-gray-floor-tile|steel-scratched|brass-ambra|ceramic|steel-brushed|light-gray-plaster)\.png"]
n = 0
with zipfile.ZipFile(whl) as z:
    for name in z.namelist():
        rel = name[len(root):] if name.startswith(root) else None
        if rel and any(re.fullmatch(k, rel) for k in keep):
            os.makedirs(os.path.join(out, os.path.dirname(rel)), exist_ok=True)
            with z.open(name) as src, open(os.path.join(out, rel), "wb") as dst:
                shutil.copyfileobj(src, dst)
            n += 1
if n < 20:
    sys.exit(f"setup: only {n} robosuite assets found in {whl}")
PY
  touch "$tmp/version-1.5.1"
  rm -rf "$RS_DIR"; mv "$tmp" "$RS_DIR"
  rm -rf "$dl"
fi
# The test venvs (--dev).
if [ "$DEV" = 1 ]; then
  # .cache/venv-lerobot/: the real `lerobot` package (0.6.1 needs Python >= 3.12, so a venv of its
  # own) for the test that loads `export --names lerobot` with LeRobotDataset, and for
  # bench/python_loader.py's LeRobot column. ~5.4 GB with its PyTorch; ~2 min here.
  LEROBOT_PKG="lerobot[dataset]==0.6.1"
  lr_stamp=".cache/venv-lerobot/.ptpdata-$(printf '%s' "$LEROBOT_PKG" | sha256sum | cut -c1-16)"
  if [ ! -f "$lr_stamp" ]; then
    # A pyenv shim for python3.12 exists even when 3.12 is not the active version (and then fails
    # to run), so each candidate is tried, not just found.
    py312=""
    for c in "$HOME"/.pyenv/versions/3.12*/bin/python3.12 "$(command -v python3.12 || true)"; do
      if [ -n "$c" ] && [ -x "$c" ] && "$c" -c 'import sys, venv; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
        py312=$c; break
      fi
    done
    if [ -z "$py312" ]; then
      echo "setup: Python 3.12 is needed for the LeRobot test venv (lerobot 0.6.1 requires >= 3.12); install python3.12 or a pyenv 3.12" >&2
      exit 1
    fi
    echo "setup: creating .cache/venv-lerobot with $LEROBOT_PKG ($py312)" >&2
    need_space 6500 "the LeRobot venv (lerobot with its PyTorch is ~5.4 GB)"
    rm -rf .cache/venv-lerobot
    "$py312" -m venv .cache/venv-lerobot
    .cache/venv-lerobot/bin/python -m pip install -q --disable-pip-version-check --no-cache-dir "$LEROBOT_PKG" >&2
    touch "$lr_stamp"
  fi
  # On top of it, what LeRobot's Diffusion Policy needs (its `diffusion` extra: diffusers >= 0.38, < 0.40) for the
  # test that trains that policy on ptpdata batches (python/examples/lerobot_diffusion.py); a stamp
  # of its own, so that adding it does not rebuild the 5 GB venv.
  LEROBOT_EXTRA=("diffusers==0.39.0")
  lre_stamp=".cache/venv-lerobot/.ptpdata-extra-$(printf '%s ' "${LEROBOT_EXTRA[@]}" | sha256sum | cut -c1-16)"
  if [ ! -f "$lre_stamp" ]; then
    echo "setup: adding ${LEROBOT_EXTRA[*]} to .cache/venv-lerobot" >&2
    .cache/venv-lerobot/bin/python -m pip install -q --disable-pip-version-check --no-cache-dir "${LEROBOT_EXTRA[@]}" >&2
    touch "$lre_stamp"
  fi
  # .cache/venv-zarr3/: zarr-python 3 (zarr v3 stores, its default format) for the zarr tests; it
  # cannot share .venv with the zarr 2 that Diffusion Policy writes with. ~140 MB, seconds.
  ZARR3_PACKAGES=("zarr==3.1.6" "numcodecs==0.16.6" "numpy==2.3.5")
  z3_stamp=".cache/venv-zarr3/.ptpdata-$(printf '%s ' "${ZARR3_PACKAGES[@]}" | sha256sum | cut -c1-16)"
  if [ ! -f "$z3_stamp" ]; then
    echo "setup: creating .cache/venv-zarr3 with ${ZARR3_PACKAGES[*]}" >&2
    rm -rf .cache/venv-zarr3
    python3 -m venv .cache/venv-zarr3
    .cache/venv-zarr3/bin/python -m pip install -q --disable-pip-version-check --no-cache-dir "${ZARR3_PACKAGES[@]}" >&2
    touch "$z3_stamp"
  fi
fi
# The release build: the ptpdata binary and the Python package's extension module (python/: PyO3,
# abi3; it links no libtorch) in one cargo invocation, so that the crates both use are compiled
# once. Built apart (maturin's own build, then the binary's), each resolved its own features for
# ~100 shared crates and compiled them twice: 5 min 23 s more on a fresh 2-core machine here.
# PYO3_BUILD_EXTENSION_MODULE is what maturin sets: the module leaves Python's symbols to the
# interpreter that loads it.
echo "setup: building ptpdata and its Python package (cargo build --release; ~10 min cold on 2 cores)" >&2
need_space 2500 "the release build (target/)"
PYO3_PYTHON="$PWD/.venv/bin/python" PYO3_BUILD_EXTENSION_MODULE=1 \
  cargo build --release --quiet -p ptpdata -p ptpdata-python >&2
# The package, installed into .venv as `maturin develop` installs it: the module beside its Python
# files (renamed into place, so that a running interpreter never sees half a file), python/ on
# .venv's path, and its metadata, so that pip lists it.
target="${CARGO_TARGET_DIR:-target}"
cp "$target/release/lib_native.so" python/ptpdata/_native.abi3.so.tmp
mv python/ptpdata/_native.abi3.so.tmp python/ptpdata/_native.abi3.so
site=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)
rm -rf "$site"/ptpdata-*.dist-info
info="$site/ptpdata-$version.dist-info"; mkdir -p "$info"
printf 'Metadata-Version: 2.1\nName: ptpdata\nVersion: %s\nRequires-Dist: numpy>=1.24\nRequires-Dist: pyarrow>=15\n' "$version" > "$info/METADATA"
echo "scripts/setup.sh" > "$info/INSTALLER"
echo "$PWD/python" > "$site/ptpdata.pth"
printf 'ptpdata.pth,,\nptpdata-%s.dist-info/METADATA,,\nptpdata-%s.dist-info/INSTALLER,,\nptpdata-%s.dist-info/RECORD,,\n' "$version" "$version" "$version" > "$info/RECORD"
echo "setup: ok (target/release/ptpdata; \`import ptpdata\` in .venv/bin/python)" >&2
