#!/usr/bin/env bash
# check-cuda.sh — `make check-cuda`: build anytop with `--features cuda` on a machine without a GPU.
#
# The CUDA toolkit comes from NVIDIA's PyPI wheels (CUDA 13.0 update 2, the versions pinned by the PyPI
# meta-package cuda-toolkit==13.0.2): nvcc + cudafe++/ptxas/fatbinary/nvlink, cicc (nvvm), the crt and
# runtime headers, CCCL (cub/thrust/libcu++), and the shared libraries candle's cudarc links against
# (cudart, nvrtc, cublas, cublasLt, curand). They are downloaded once into $ANYTOP_CUDA_CACHE (default
# out/cache/cuda), checked against the sha256 below, and unpacked into $ANYTOP_CUDA_CACHE/cuda-13.0.2, a
# toolkit laid out like /usr/local/cuda. The CUDA-12 wheels cannot be used: nvidia-cuda-nvcc-cu12 ships
# ptxas and libnvvm but no nvcc.
#
# The driver library (libcuda.so.1) is part of the GPU driver and no wheel ships it; cudarc links it
# (`-lcuda`), so a link-time stub is generated here, like the toolkit's own lib/stubs/libcuda.so: every
# `cu*` entry point cudarc declares, as empty functions, with soname libcuda.so.1. At run time the real
# driver's libcuda.so.1 is used. The stub sits in lib/stubs, which cudarc's build script adds to the link
# search path (never to LD_LIBRARY_PATH).
#
# Usage: scripts/check-cuda.sh            fetch (if needed) + build lib, bench and the anytop CLI
#        scripts/check-cuda.sh --fetch    only fetch, verify and unpack (exit 3 when the wheels cannot be fetched)
#        scripts/check-cuda.sh --env      print the environment for a manual build (eval "$(... --env)")
# Environment: ANYTOP_CUDA_CACHE (wheel cache + toolkit), CUDA_COMPUTE_CAP (default 80: PTX for sm_80 and
# newer, JIT-compiled by the driver on e.g. an H100; 90 for H100-native), ANYTOP_CUDA_TARGET_DIR (default
# target/cuda, or $CARGO_TARGET_DIR/cuda when that is set: kept apart from the CPU build so that
# target/release/anytop stays a CPU binary), CARGO, PYTHON.
set -euo pipefail
cd "$(dirname "$0")/.."

CACHE=${ANYTOP_CUDA_CACHE:-out/cache/cuda}
mkdir -p "$CACHE"
CACHE=$(cd "$CACHE" && pwd)
PREFIX=$CACHE/cuda-13.0.2
PYTHON=${PYTHON:-python3}
CARGO=${CARGO:-cargo}

# wheel file name, then its sha256 (PyPI, manylinux x86_64)
WHEELS=(
  nvidia_cuda_nvcc-13.0.88-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl      56fe502eb77625a12f25172caa3cdddb4e4c8ba2c8c17dba44b164761b380f03
  nvidia_nvvm-13.0.88-py3-none-manylinux2010_x86_64.manylinux_2_12_x86_64.whl           c5f41ffeb6466944a026dfa5317d7d85355c119bbec279205d22f1869d1054e0
  nvidia_cuda_crt-13.0.88-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl       2c8043c7c9e02492716426e9919fc78d2c5b3b2a7a768a88e952676b08aa55a4
  nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl   7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548
  nvidia_cuda_cccl-13.0.85-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl      e0da7ad981f3a8aff08241b5bfc1af868742a63e2762f53a5171c492ef242649
  nvidia_cuda_nvrtc-13.0.88-py3-none-manylinux2010_x86_64.manylinux_2_12_x86_64.whl     ad9b6d2ead2435f11cbb6868809d2adeeee302e9bb94bcf0539c7a40d80e8575
  nvidia_curand-10.4.0.35-py3-none-manylinux_2_27_x86_64.whl                            1aee33a5da6e1db083fe2b90082def8915f30f3248d5896bcec36a579d941bfc
  nvidia_cublas-13.1.0.3-py3-none-manylinux_2_27_x86_64.whl                             ee8722c1f0145ab246bccb9e452153b5e0515fd094c3678df50b2a0888b8b171
)
# the same, as pip requirements
REQS=(nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-crt==13.0.88 nvidia-cuda-runtime==13.0.96
      nvidia-cuda-cccl==13.0.85 nvidia-cuda-nvrtc==13.0.88 nvidia-curand==10.4.0.35 nvidia-cublas==13.1.0.3)

fetch() {
  local missing=() i
  for ((i = 0; i < ${#WHEELS[@]}; i += 2)); do
    [ -f "$CACHE/${WHEELS[i]}" ] || missing+=("${REQS[i / 2]}")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    command -v "$PYTHON" >/dev/null || { echo "check-cuda: $PYTHON (with pip) is needed to fetch the CUDA wheels" >&2; return 3; }
    echo "check-cuda: downloading ${missing[*]} into $CACHE (about 680 MB in all)"
    "$PYTHON" -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
      --platform manylinux2010_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_27_x86_64 \
      -q -d "$CACHE" "${missing[@]}" || { echo "check-cuda: the CUDA wheels could not be fetched from PyPI" >&2; return 3; }
  fi
  for ((i = 0; i < ${#WHEELS[@]}; i += 2)); do
    sh scripts/check-sha256.sh "$CACHE/${WHEELS[i]}" "${WHEELS[i + 1]}"
  done
}

unpack() {
  local stamp=$PREFIX/.unpacked
  local want
  want=$(printf '%s\n' "${WHEELS[@]}" | sha256sum | cut -d' ' -f1)
  [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && return 0
  echo "check-cuda: unpacking the toolkit into $PREFIX"
  rm -rf "$PREFIX"
  mkdir -p "$PREFIX"
  local files=() i
  for ((i = 0; i < ${#WHEELS[@]}; i += 2)); do files+=("$CACHE/${WHEELS[i]}"); done
  # nvidia/cu13/* -> $PREFIX/*, keeping the executable bits (zipfile does not); libnvblas is not needed
  "$PYTHON" - "$PREFIX" "${files[@]}" <<'EOF'
import os, sys, zipfile
prefix, wheels = sys.argv[1], sys.argv[2:]
for w in wheels:
    with zipfile.ZipFile(w) as z:
        for info in z.infolist():
            name = info.filename
            if not name.startswith("nvidia/cu13/") or name.endswith("/") or "libnvblas" in name:
                continue
            dest = os.path.join(prefix, name[len("nvidia/cu13/"):])
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            with z.open(info) as src, open(dest, "wb") as out:
                while True:
                    chunk = src.read(1 << 20)
                    if not chunk:
                        break
                    out.write(chunk)
            mode = (info.external_attr >> 16) & 0o777
            if mode:
                os.chmod(dest, mode)
            if "/bin/" in "/" + name[len("nvidia/cu13/"):] and not name.endswith((".profile", ".stub")):
                os.chmod(dest, 0o755)
EOF
  # the layout nvcc.profile and cudarc expect: targets/x86_64-linux/{include,lib}, unversioned .so links
  mkdir -p "$PREFIX/targets/x86_64-linux"
  ln -sfn ../../include "$PREFIX/targets/x86_64-linux/include"
  ln -sfn ../../lib "$PREFIX/targets/x86_64-linux/lib"
  ln -sfn lib "$PREFIX/lib64"
  local so
  for so in "$PREFIX"/lib/lib*.so.[0-9]*; do
    local base=${so##*/}
    base=${base%%.so.*}.so
    case "$base" in *.alt.so | *builtins*) continue ;; esac
    [ -e "$PREFIX/lib/$base" ] || ln -s "${so##*/}" "$PREFIX/lib/$base"
  done
  echo "$want" >"$stamp"
}

# libcuda.so link stub (soname libcuda.so.1), from cudarc's list of driver entry points.
libcuda_stub() {
  local stub=$PREFIX/lib/stubs/libcuda.so
  [ -f "$stub" ] && return 0
  local cudarc
  cudarc=$("$CARGO" metadata --format-version 1 --features cuda 2>/dev/null |
    "$PYTHON" -c 'import json,sys; print(next(p["manifest_path"] for p in json.load(sys.stdin)["packages"] if p["name"] == "cudarc"))')
  cudarc=$(dirname "$cudarc")
  mkdir -p "$PREFIX/lib/stubs"
  grep -ohE '^\s+fn cu[A-Za-z0-9_]+\(' "$cudarc"/src/driver/sys/mod.rs | sed -E 's/^\s+fn (cu[A-Za-z0-9_]+)\(/\1/' |
    sort -u | sed 's/.*/void &(void) {}/' >"$PREFIX/lib/stubs/libcuda_stub.c"
  cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$stub" "$PREFIX/lib/stubs/libcuda_stub.c"
  echo "check-cuda: libcuda.so link stub with $(wc -l <"$PREFIX/lib/stubs/libcuda_stub.c") entry points (cudarc $(basename "$cudarc"))"
}

cuda_env() {
  export CUDA_HOME=$PREFIX CUDA_PATH=$PREFIX CUDA_ROOT=$PREFIX CUDA_TOOLKIT_ROOT_DIR=$PREFIX
  export NVCC=$PREFIX/bin/nvcc
  export PATH=$PREFIX/bin:$PATH
  export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-80}
  # never the CPU build's directory: a CARGO_TARGET_DIR set for the CPU build gets a cuda/ folder inside
  local dir=${ANYTOP_CUDA_TARGET_DIR:-}
  [ -n "$dir" ] || dir=${CARGO_TARGET_DIR:+$CARGO_TARGET_DIR/cuda}
  export CARGO_TARGET_DIR=${dir:-target/cuda}
}

case "${1:-}" in
  --fetch)
    fetch || exit $?
    unpack
    exit 0
    ;;
  --env)
    cuda_env
    for v in CUDA_HOME CUDA_PATH CUDA_ROOT CUDA_TOOLKIT_ROOT_DIR NVCC PATH CUDA_COMPUTE_CAP CARGO_TARGET_DIR; do
      printf 'export %s=%q\n' "$v" "${!v}"
    done
    exit 0
    ;;
  "") ;;
  *) echo "usage: $0 [--fetch|--env]" >&2; exit 2 ;;
esac

fetch || exit $?
unpack
libcuda_stub
cuda_env
"$NVCC" --version | tail -n 2
start=$(date +%s)
# the library, the bench and the CLI in one build (separate builds of the root package and the workspace
# resolve different dependency features and compile candle twice)
"$CARGO" build --release --workspace --bins --features anytop/cuda
echo "check-cuda: CUDA build OK in $(($(date +%s) - start)) s (compute cap $CUDA_COMPUTE_CAP, CUDA 13.0, binaries in $CARGO_TARGET_DIR/release)"
echo "check-cuda: to run them on a GPU machine: LD_LIBRARY_PATH=$PREFIX/lib (or a CUDA 13 install) and an NVIDIA driver >= 580"
