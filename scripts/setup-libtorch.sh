#!/usr/bin/env bash
# Fetch libtorch 2.13.0 from PyPI wheels (idempotent).
#
#   scripts/setup-libtorch.sh               CPU libtorch into .libtorch/ (the default build)
#   scripts/setup-libtorch.sh --cuda        CUDA 13 libtorch into .libtorch-cuda/ (about 2.6 GB of
#                                           wheels, 3.7 GB unpacked); build with `make build-cuda`
#   scripts/setup-libtorch.sh [--cuda] --dry-run
#                                           say what would be fetched and kept, fetch nothing
#
# download.pytorch.org is not reachable from our machines; PyPI is. PyPI's Linux torch wheel is the
# CUDA build. For the CPU libtorch we take only the headers and the CPU libraries from it, plus the
# two small CUDA runtime libraries that libtorch_cpu.so's RUNPATH expects; libtorch_cuda*.so is
# never extracted, so torch-sys links CPU only. For --cuda we also keep torch's CUDA libraries and
# the lib/ folders of the nvidia-* wheels torch 2.13.0 requires (the versions its metadata pins,
# via cuda-toolkit 13.0.3), laid out as pip would (torch/lib beside nvidia/*/lib), so the RUNPATHs
# baked into torch's libraries ($ORIGIN/../../nvidia/...) find them. Every wheel is hash-pinned.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
want="2.13.0"
cuda=0
dry_run=0
for arg in "$@"; do
  case "$arg" in
    --cuda) cuda=1 ;;
    --dry-run) dry_run=1 ;;
    *) echo "setup-libtorch: unknown option $arg (use --cuda, --dry-run)" >&2; exit 2 ;;
  esac
done

torch_req='torch==2.13.0 --hash=sha256:60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7'
cpu_reqs="$torch_req
nvidia-cuda-runtime==13.0.96 --hash=sha256:7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548
nvidia-cuda-cupti==13.0.85 --hash=sha256:4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8"
# The runtime wheels torch 2.13.0 loads on a GPU (manylinux x86_64), from its Requires-Dist.
cuda_reqs="$cpu_reqs
nvidia-cublas==13.1.1.3 --hash=sha256:37936a16db8fe4ac1f065c2139360608a543a09275cb1a1af612e08cfa065436
nvidia-cuda-nvrtc==13.0.88 --hash=sha256:ad9b6d2ead2435f11cbb6868809d2adeeee302e9bb94bcf0539c7a40d80e8575
nvidia-cufft==12.0.0.61 --hash=sha256:6c44f692dce8fd5ffd3e3df134b6cdb9c2f72d99cf40b62c32dde45eea9ddad3
nvidia-cufile==1.15.1.6 --hash=sha256:08a3ecefae5a01c7f5117351c64f17c7c62efa5fffdbe24fc7d298da19cd0b44
nvidia-curand==10.4.0.35 --hash=sha256:1aee33a5da6e1db083fe2b90082def8915f30f3248d5896bcec36a579d941bfc
nvidia-cusolver==12.0.4.66 --hash=sha256:0a759da5dea5c0ea10fd307de75cdeb59e7ea4fcb8add0924859b944babf1112
nvidia-cusparse==12.6.3.3 --hash=sha256:2b3c89c88d01ee0e477cb7f82ef60a11a4bcd57b6b87c33f789350b59759360b
nvidia-nvjitlink==13.0.88 --hash=sha256:13a74f429e23b921c1109976abefacc69835f2f433ebd323d3946e11d804e47b
nvidia-nvtx==13.0.85 --hash=sha256:4936d1d6780fbe68db454f5e72a42ff64d1fd6397df9f363ae786930fd5c1cd4
nvidia-cudnn-cu13==9.20.0.48 --hash=sha256:0c45dd8eeb50b603f07995b1b300c62ffe6a1980482b82b3bcf94a4ca9d49304
nvidia-cusparselt-cu13==0.8.1 --hash=sha256:786ce87568c303fadb5afcc7102d454cd3040d75f6f8626f5db460d1871f4dd0
nvidia-nccl-cu13==2.29.7 --hash=sha256:edd81538446786ec3b73972543e53bb43bcaf0bfc8ef76cb679fcc390ffe136d
nvidia-nvshmem-cu13==3.4.5 --hash=sha256:290f0a2ee94c9f3687a02502f3b9299a9f9fe826e6d0287ee18482e78d495b80"

if [ "$cuda" = 1 ]; then
  dest="$root/.libtorch-cuda"
  reqs="$cuda_reqs"
  # A library in torch/lib that must be there when the set-up is complete.
  marker="torch/lib/libtorch_cuda.so"
  size="about 2.6 GB of wheels, 3.7 GB unpacked"
else
  dest="$root/.libtorch"
  reqs="$cpu_reqs"
  marker="nvidia/cu13/lib/libcudart.so.13"
  size="about 540 MB"
fi
name="$(basename "$dest")"

if [ "$dry_run" = 1 ]; then
  echo "setup-libtorch: would fetch libtorch $want into $name/ ($size), hash-pinned:"
  printf '%s\n' "$reqs" | sed 's/^/  /'
  if [ "$cuda" = 1 ]; then
    echo "keeping torch/include/, torch/lib/*.so* (not libtorch_python.so) and nvidia/*/lib/*.so*"
    echo "then: LIBTORCH=$dest/torch cargo build --release --target-dir target/cuda"
  else
    echo "keeping torch/include/, libtorch_cpu.so, libtorch.so, libc10.so, libgomp.so.1, libcudart.so.13, libcupti.so.13"
  fi
  exit 0
fi

installed() {
  [ -f "$dest/torch/build-version" ] && [ "$(cat "$dest/torch/build-version")" = "$want" ] \
    && [ -f "$dest/torch/lib/libtorch_cpu.so" ] && [ -f "$dest/$marker" ]
}
if installed; then exit 0; fi
mkdir -p "$dest/wheels"
# One run at a time: a second one waits here, then finds the install done. The lock is on the open
# file, so a child still unpacking after its shell was killed holds it too.
exec 9>"$dest/.lock"
if ! flock -n 9; then
  echo "setup-libtorch: another setup-libtorch run holds $name/.lock; waiting for it"
  flock 9
  if installed; then echo "setup-libtorch: ready in $name/torch (set up by the other run)"; exit 0; fi
fi
# Left by a run killed mid-way (the EXIT trap does not run on kill -9); under the lock, none is live.
for stale in "$dest"/extract.* "$dest"/old.*; do
  if [ -e "$stale" ]; then
    echo "setup-libtorch: removing $name/$(basename "$stale"), left by an interrupted run"
    rm -rf "$stale"
  fi
done
echo "setup-libtorch: fetching libtorch $want from PyPI wheels into $name/ ($size, once)"
req="$dest/wheels/requirements.txt"
printf '%s\n' "$reqs" > "$req"
platforms=(--platform manylinux_2_28_x86_64 --platform manylinux_2_25_x86_64
           --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
if [ "$cuda" = 1 ]; then
  # The nvidia wheels carry older and in-between manylinux tags.
  platforms+=(--platform manylinux_2_27_x86_64 --platform manylinux_2_18_x86_64
              --platform manylinux_2_12_x86_64 --platform manylinux2010_x86_64
              --platform manylinux_2_5_x86_64 --platform manylinux1_x86_64)
fi
# pip's last word on an unreachable index is "from versions: none", which reads like a bad pin.
if ! python3 -m pip download --quiet --no-deps --only-binary=:all: --require-hashes \
  --python-version 3.11 "${platforms[@]}" \
  -d "$dest/wheels" -r "$req"; then
  echo "setup-libtorch: the download from PyPI failed; check the network or proxy (PIP_INDEX_URL," \
       "HTTPS_PROXY) and run again; the install in $name/ was not changed" >&2
  exit 1
fi
tmp="$(mktemp -d "$dest/extract.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT
# The pinned hashes name the wheels to unpack: any other *.whl in the cache (a stale pin's, one kept
# by WRIZZ_KEEP_WHEELS=1, a stray or truncated file) is removed, not unpacked.
hashes="$(printf '%s\n' "$reqs" | sed 's/.*--hash=sha256://')"
python3 - "$dest/wheels" "$tmp" "$cuda" "$hashes" <<'PY'
import sys, zipfile, glob, os, hashlib
wheels, out, cuda, pinned = sys.argv[1], sys.argv[2], sys.argv[3] == "1", set(sys.argv[4].split())
cpu_libs = {"torch/lib/libtorch_cpu.so", "torch/lib/libc10.so", "torch/lib/libtorch.so", "torch/lib/libgomp.so.1",
            "nvidia/cu13/lib/libcudart.so.13", "nvidia/cu13/lib/libcupti.so.13"}
def keep(name):
    if name.startswith("torch/include/") or name in cpu_libs:
        return True
    if not cuda:
        return False
    parts = name.split("/")
    if name.startswith("torch/lib/") and ".so" in name:
        return not name.endswith("libtorch_python.so")
    # Shared libraries only: the wheels' static archives are of no use to a link against libtorch.
    return len(parts) == 4 and parts[0] == "nvidia" and parts[2] == "lib" and ".so" in parts[3]
def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
found = {}
for whl in sorted(glob.glob(os.path.join(wheels, "*.whl"))):
    digest = sha256(whl)
    if digest in pinned:
        found[digest] = whl
    else:
        print("setup-libtorch: removing " + os.path.basename(whl) + " from the wheel cache (not a pinned wheel)")
        os.remove(whl)
lost = pinned - set(found)
if lost:
    sys.exit("setup-libtorch: pip left no wheel with sha256 " + ", ".join(sorted(lost)))
for whl in sorted(found.values()):
    with zipfile.ZipFile(whl) as z:
        for name in z.namelist():
            if keep(name):
                z.extract(name, out)
must = cpu_libs | ({"torch/lib/libtorch_cuda.so", "torch/lib/libc10_cuda.so",
                    "nvidia/cu13/lib/libcublas.so.13", "nvidia/cudnn/lib/libcudnn.so.9"} if cuda else set())
missing = [p for p in sorted(must) if not os.path.exists(os.path.join(out, p))]
if missing:
    sys.exit("setup-libtorch: wheels lack " + ", ".join(missing))
PY
# Swap by renames, never deleting in place: the old tree is moved aside only to be replaced at once,
# and deleted after. build-version, written last, is what says the install is complete.
old="$(mktemp -d "$dest/old.XXXXXX")"
for part in torch nvidia; do
  if [ -e "$dest/$part" ]; then mv "$dest/$part" "$old/$part"; fi
  mv "$tmp/$part" "$dest/$part"
done
echo "$want" > "$dest/torch/build-version"
rm -rf "$old"
if [ "${WRIZZ_KEEP_WHEELS:-0}" != "1" ]; then rm -f "$dest"/wheels/*.whl; fi
echo "setup-libtorch: ready in $name/torch"
