#!/usr/bin/env bash
# Build the wrizz that scripts/gpu-check.sh runs on a GPU machine which reaches no network but
# has its own PyTorch: .gpu/wrizz-VERSION, linked against the CUDA libtorch of PyTorch VERSION
# (that machine's python3 torch, whose libraries it loads there) and stripped to about 10 MB, so
# it can be carried there.
#
#   scripts/gpu-bundle.sh [VERSION]     2.13.0 (the default; what wrizz builds with) or 2.11.0
#
# The version must match exactly: a binary compiled against 2.13's headers starts on 2.11's
# libraries but reads tensors wrongly (their C++ layout changed), and tch compiles only against
# the libtorch it was written for. So 2.13.0 is the repository as it is (tch 0.26, the CUDA
# libtorch of `scripts/setup-libtorch.sh --cuda`), and 2.11.0 is a copy of it built with tch 0.24,
# tch's release for libtorch 2.11, whose API wrizz's code also compiles against. Only the torch
# wheel is needed for 2.11.0 (PyPI's Linux wheel is the CUDA build, about 530 MB; hash-pinned):
# the nvidia-* libraries are not needed to link (--allow-shlib-undefined), since the GPU
# machine's PyTorch has them.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
version="${1:-2.13.0}"
mkdir -p .gpu
case "$version" in
  2.13.0)
    bash scripts/setup-libtorch.sh --cuda
    LIBTORCH="$root/.libtorch-cuda/torch" cargo build --release --target-dir target/gpu-2.13.0 --bin wrizz
    built=target/gpu-2.13.0/release/wrizz
    ;;
  2.11.0)
    tch=0.24
    wheel_req='torch==2.11.0 --hash=sha256:0f68f4ac6d95d12e896c3b7a912b5871619542ec54d3649cf48cc1edd4dd2756'
    lib=".gpu/libtorch-$version"
    if [ ! -f "$lib/torch/lib/libtorch_cuda.so" ]; then
      wheels=$(mktemp -d)
      trap 'rm -rf "$wheels"' EXIT
      echo "gpu-bundle: fetching the torch $version wheel from PyPI (about 530 MB, once)"
      printf '%s\n' "$wheel_req" > "$wheels/requirements.txt"
      python3 -m pip download --quiet --no-deps --only-binary=:all: --require-hashes \
        --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 \
        -d "$wheels" -r "$wheels/requirements.txt"
      rm -rf "$lib.partial"
      mkdir -p "$lib.partial"
      unzip -q "$wheels"/torch-*.whl 'torch/include/*' 'torch/lib/*' 'torch/share/*' -d "$lib.partial"
      rm -rf "$lib"
      mv "$lib.partial" "$lib"
    fi
    # The tracked tree, with tch and torch-sys at the version for this libtorch.
    src="target/gpu-src-$version"
    rm -rf "$src"
    mkdir -p "$src"
    git ls-files -z | xargs -0 cp --parents -t "$src"
    sed -i -E "s/^(tch|torch-sys) = \\{ version = \"[0-9.]+\"/\\1 = { version = \"$tch\"/" "$src/Cargo.toml"
    grep -q "^tch = { version = \"$tch\"" "$src/Cargo.toml" || { echo "gpu-bundle: could not set tch $tch in Cargo.toml" >&2; exit 1; }
    (cd "$src" && LIBTORCH="$root/$lib/torch" RUSTFLAGS="-C link-arg=-Wl,--allow-shlib-undefined" \
      cargo build --release --target-dir "$root/target/gpu-$version" --bin wrizz)
    built="target/gpu-$version/release/wrizz"
    ;;
  *)
    echo "gpu-bundle: no recipe for PyTorch $version (2.13.0 or 2.11.0); carry wheels of torch 2.13.0 there instead, or add its tch version here" >&2
    exit 2
    ;;
esac
strip -o ".gpu/wrizz-$version" "$built"
echo "gpu-bundle: .gpu/wrizz-$version ($(du -h ".gpu/wrizz-$version" | cut -f1)); on the GPU machine, carry .gpu/wrizz-$version and run scripts/gpu-check.sh"
