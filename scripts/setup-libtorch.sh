#!/usr/bin/env bash
# Fetch a CPU libtorch 2.13.0 from PyPI wheels into .libtorch/ (idempotent).
# download.pytorch.org is not reachable from our machines; PyPI is. We take only the headers and
# the CPU libraries from the torch wheel, plus the two small CUDA runtime libraries that
# libtorch_cpu.so's RUNPATH expects. libtorch_cuda*.so is never extracted, so torch-sys links CPU only.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/.libtorch"
want="2.13.0"
if [ -f "$dest/torch/build-version" ] && [ "$(cat "$dest/torch/build-version")" = "$want" ] \
   && [ -f "$dest/torch/lib/libtorch_cpu.so" ] && [ -f "$dest/nvidia/cu13/lib/libcudart.so.13" ]; then
  exit 0
fi
echo "setup-libtorch: fetching libtorch $want from PyPI wheels into .libtorch/ (about 540 MB, once)"
mkdir -p "$dest/wheels"
req="$dest/wheels/requirements.txt"
cat > "$req" <<REQ
torch==2.13.0 --hash=sha256:60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7
nvidia-cuda-runtime==13.0.96 --hash=sha256:7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548
nvidia-cuda-cupti==13.0.85 --hash=sha256:4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8
REQ
python3 -m pip download --quiet --no-deps --only-binary=:all: --require-hashes \
  --python-version 3.11 \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_25_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$dest/wheels" -r "$req"
tmp="$(mktemp -d "$dest/extract.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT
python3 - "$dest/wheels" "$tmp" <<'PY'
import sys, zipfile, glob, os
wheels, out = sys.argv[1], sys.argv[2]
keep_lib = {"torch/lib/libtorch_cpu.so", "torch/lib/libc10.so", "torch/lib/libtorch.so", "torch/lib/libgomp.so.1",
            "nvidia/cu13/lib/libcudart.so.13", "nvidia/cu13/lib/libcupti.so.13"}
for whl in sorted(glob.glob(os.path.join(wheels, "*.whl"))):
    with zipfile.ZipFile(whl) as z:
        for name in z.namelist():
            if name.startswith("torch/include/") or name in keep_lib:
                z.extract(name, out)
missing = [p for p in keep_lib if not os.path.exists(os.path.join(out, p))]
if missing:
    sys.exit("setup-libtorch: wheel lacks " + ", ".join(missing))
PY
rm -rf "$dest/torch" "$dest/nvidia"
mv "$tmp/torch" "$dest/torch"
mv "$tmp/nvidia" "$dest/nvidia"
echo "$want" > "$dest/torch/build-version"
if [ "${WRIZZ_KEEP_WHEELS:-0}" != "1" ]; then rm -f "$dest"/wheels/*.whl; fi
echo "setup-libtorch: ready in .libtorch/torch"
