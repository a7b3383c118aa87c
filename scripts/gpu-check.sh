#!/usr/bin/env bash
# The CUDA checks of issue 10 (item 13) and issue 13 (item 5), in one short run on a machine with
# an NVIDIA GPU, its driver and a python3 with PyTorch (whose libraries wrizz links at run time).
#
#   scripts/gpu-check.sh [OUT_DIR]
#   scripts/gpu-check.sh --rehearse [OUT_DIR]   the same steps on the CPU with target/release/wrizz
#                                               and tiny sizes, to check the script itself here
#
# Its checks use python3 with numpy (the GPU machine's PyTorch has it).
#
# It needs .gpu/wrizz-VERSION for that PyTorch's VERSION, which `scripts/gpu-bundle.sh VERSION`
# builds beside the checkout (stripped, about 10 MB: small enough to carry to a machine that
# reaches no network; it loads that machine's torch libraries). A device session carries it
# (`carry: [".gpu/wrizz-2.11.0"]`, say) and runs `scripts/gpu-check.sh` as one command. It then:
#   1. trains a mean-teacher run with --device cuda on synthetic scenes (fp32, the CUDA default,
#      12 epochs of 96 scenes at 240x424), and a short bf16 one;
#   2. scores the CUDA-trained checkpoint on CUDA and on the CPU: HDR equal within 0.01 at every
#      tau, and the teacher better than a flat map;
#   3. predicts the same images on CUDA and on the CPU: maps within 0.05 (--format npy);
#   4. runs `bench-train --device cuda --json` at 240x424: batch-1 latency in fp32 and bf16,
#      training img/s, and the GEMM ceiling, then the step's phases in both precisions
#      (`--profile-loop phases`), for docs/benchmarks.md;
#   5. exports the run as TorchScript (`wrizz export-model`), loads it in that PyTorch on the GPU,
#      compares its maps with predict's on the CPU (within 0.05) and times batch-1 fp32.
# A failed step is reported and the others still run (2, 3 and 5 need 1); the exit status is 1 if
# any failed. Everything it measures lands in OUT_DIR (default $OUT, else /tmp/gpu-check).
set -euo pipefail
cd "$(dirname "$0")/.."
rehearse=0
if [ "${1:-}" = --rehearse ]; then rehearse=1; shift; fi
out="${1:-${OUT:-/tmp/gpu-check}}"
mkdir -p "$out"
log="$out/gpu-check.log"
exec > >(tee "$log") 2>&1
say() { echo "gpu-check: $*"; }
fail() { echo "gpu-check: FAILED: $*"; exit 1; }

if [ "$rehearse" = 1 ]; then
  dev=cpu bin="${WRIZZ_GPU_BIN:-target/release/wrizz}" size=64x112 scenes=12 epochs=2 bench=(--size 64x112 --runs 3 --steps 1 --scenes 4) phases=(--size 64x112 --runs 1)
  say "rehearsal: every step on the CPU with $bin, at $size"
else
  dev=cuda size=240x424 scenes=96 epochs=12 bench=(--runs 50 --steps 10 --scenes 64) phases=(--runs 5)
  torch_version=$(python3 -c 'import torch; print(torch.__version__.split("+")[0])') ||
    fail "python3 has no PyTorch here: its CUDA libraries are what wrizz loads"
  bin="${WRIZZ_GPU_BIN:-.gpu/wrizz-$torch_version}"
  [ -x "$bin" ] || fail "no $bin for this machine's PyTorch $torch_version: build it beside the checkout with scripts/gpu-bundle.sh $torch_version and carry $bin"
  # torch's own libraries, then the nvidia-* wheels' (the RUNPATHs of a pip install find these
  # from torch/lib; a binary outside site-packages needs them named).
  libs=$(python3 - <<'PY'
import glob, os, torch
lib = os.path.join(os.path.dirname(torch.__file__), "lib")
site = os.path.dirname(os.path.dirname(torch.__file__))
print(":".join([lib] + sorted(glob.glob(os.path.join(site, "nvidia", "*", "lib")))))
PY
  )
  export LD_LIBRARY_PATH="$libs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  nvidia-smi -L || true
  say "torch $torch_version, $bin"
fi
"$bin" --version

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
labeled() { # DIR COUNT SEED: synthetic scenes at 424x240 with simulated labels
  "$bin" synth -o "$1" --count "$2" --size 424x240 --seed "$3" >/dev/null
  "$bin" plan "$1/images" -o "$1/plan.json" --seed "$3" --intra-per-image 6 --cross-per-image-pair 3 >/dev/null
  "$bin" simulate --scenes "$1" --plan "$1/plan.json" -o "$1/labels.json" --seed "$3" >/dev/null
}
labeled "$work/train" "$scenes" 1
labeled "$work/val" 16 2

train_step() {
  start=$(date +%s)
  "$bin" train --images "$work/train/images" --labels "$work/train/labels.json" --out "$work/run" \
    --size "$size" --epochs "$epochs" --device "$dev" --seed 1 | tee "$out/train-$dev.txt" | tail -3
  say "   fp32 mean teacher, $epochs epochs of $scenes scenes at $size: $(( $(date +%s) - start )) s"
  "$bin" train --images "$work/train/images" --labels "$work/train/labels.json" --out "$work/run-bf16" \
    --size "$size" --epochs 2 --device "$dev" --precision bf16 --seed 1 | tee "$out/train-$dev-bf16.txt" | tail -2
}

eval_step() {
  "$bin" eval --model "$work/run" --images "$work/val/images" --labels "$work/val/labels.json" \
    --device "$dev" --json > "$out/eval-on-$dev.json"
  "$bin" eval --model "$work/run" --images "$work/val/images" --labels "$work/val/labels.json" \
    --device cpu --json > "$out/eval-on-cpu.json"
  python3 - "$out/eval-on-$dev.json" "$out/eval-on-cpu.json" "$rehearse" <<'PY'
import json, sys
on_dev, on_cpu = (json.load(open(p))["models"][0] for p in sys.argv[1:3])
keys = [k for k in on_dev if k.startswith("disagreement")]
for k in keys:
    print(f"gpu-check:    {k}: {on_dev[k]:.4f} here, {on_cpu[k]:.4f} on the CPU")
bad = [k for k in keys if abs(on_dev[k] - on_cpu[k]) > 0.01]
assert keys and not bad, f"the two devices' scores differ by more than 0.01 at {bad}"
table = on_dev["hdr"]["table_i"]
flat = table["unequal_pairs"] / table["pairs"]  # what a constant map scores
print(f"gpu-check:    HDR at tau 0.25 {table['all']:.4f}; a flat map scores {flat:.4f}")
if sys.argv[3] != "1":
    assert table["all"] < flat - 0.05, "the teacher has not learned: its HDR is about a flat map's"
PY
}

predict_step() {
  mapfile -t imgs < <(ls "$work/val/images"/*.png | head -4)
  "$bin" predict --model "$work/run" --format npy --device "$dev" -o "$work/pred-on-$dev" "${imgs[@]}" >/dev/null
  "$bin" predict --model "$work/run" --format npy --device cpu -o "$work/pred-on-cpu" "${imgs[@]}" >/dev/null
  python3 - "$work/pred-on-$dev" "$work/pred-on-cpu" "$dev" <<'PY'
import glob, os, sys
import numpy as np
worst = 0.0
for a in sorted(glob.glob(os.path.join(sys.argv[1], "*.npy"))):
    b = os.path.join(sys.argv[2], os.path.basename(a))
    worst = max(worst, float(np.abs(np.load(a) - np.load(b)).max()))
print(f"gpu-check:    largest map difference, {sys.argv[3]} vs the CPU: {worst:.2e}")
assert worst <= 0.05, "the two devices' maps differ by more than 0.05"
PY
}

bench_step() {
  "$bin" bench-train --device "$dev" "${bench[@]}" --json > "$out/bench-$dev.json"
  python3 - "$out/bench-$dev.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
print(f"gpu-check:    GEMM bf16 {r['gemm_bf16_gflops']:.0f}, fp32 {r.get('gemm_fp32_gflops', float('nan')):.0f} GFLOP/s; batch-1 {r['infer_ms']:.2f} ms ({r['infer_path']}); "
      f"training {r['train_img_s']:.1f} img/s end to end")
for row in r["inference"]:
    print(f"gpu-check:    {row['precision']}: unfolded {row['unfolded_ms']:.2f} ms, folded {row['folded_ms']:.2f} ms")
for row in r["training"]:
    print(f"gpu-check:    {row['precision']}: pure step {row['pure_img_s']:.1f} img/s, end to end {row['end_to_end_img_s']:.1f} img/s")
PY
  # The step by phase (forwards, backward, Adam, EMA): the profile that runs on a GPU machine
  # without perf.
  for p in fp32 bf16; do
    "$bin" bench-train --device "$dev" "${phases[@]}" --profile-loop phases --precision "$p" \
      > "$out/phases-$dev-$p.txt"
    sed "s/^/gpu-check:    $p /" "$out/phases-$dev-$p.txt"
  done
}

export_step() {
  # Scenes at the model's own size, so predict's input is the PNG itself (no resize to repeat).
  local h=${size%x*} w=${size#*x}
  "$bin" synth -o "$work/at-size" --count 4 --size "${w}x${h}" --seed 3 >/dev/null
  "$bin" predict --model "$work/run" --format npy --device cpu -o "$work/ts-ref" "$work/at-size/images" >/dev/null
  "$bin" export-model --model "$work/run" -o "$work/travnet.pt" | tee "$out/export.txt" | head -1
  python3 - "$work/travnet.pt" "$work/at-size/images" "$work/ts-ref" "$dev" <<'PY'
import glob, os, statistics, sys, time
import numpy as np
try:
    import torch
except ImportError:
    print("gpu-check:    skipped: this python3 has no PyTorch to load the module with")
    sys.exit(0)
from PIL import Image
pt, images, ref, dev = sys.argv[1:5]
torch.set_grad_enabled(False)
m = torch.jit.load(pt, map_location=dev)
worst = 0.0
for p in sorted(glob.glob(os.path.join(images, "*.png"))):
    x = torch.from_numpy(np.asarray(Image.open(p).convert("RGB")).copy()).permute(2, 0, 1)[None].float().div(255).to(dev)
    got = m(x)[0, 0].cpu().numpy()
    want = np.load(os.path.join(ref, os.path.basename(p)[:-4] + ".npy"))
    worst = max(worst, float(np.abs(got - want).max()))
print(f"gpu-check:    TorchScript on {dev} vs predict on the CPU: largest map difference {worst:.2e}")
assert worst <= 0.05, "the exported module's maps differ from predict's by more than 0.05"
sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
for _ in range(5):
    m(x)
sync()
t = []
for _ in range(50):
    s = time.perf_counter(); m(x); sync(); t.append((time.perf_counter() - s) * 1e3)
print(f"gpu-check:    TorchScript batch-1 on {dev}, fp32: median {statistics.median(t):.2f} ms (min {min(t):.2f})")
PY
}

# Each step in a subshell with -e, so that one failing ends that step alone.
failed=()
step() { # NAME FUNCTION
  say "$1"
  if [[ "$2" == eval_step || "$2" == predict_step || "$2" == export_step ]] && [[ " ${failed[*]} " == *" train_step "* ]]; then
    say "   skipped: training failed"
    failed+=("$2")
    return
  fi
  set +e
  (set -e; "$2")
  local rc=$?
  set -e
  if [ "$rc" != 0 ]; then
    say "   FAILED (exit $rc)"
    failed+=("$2")
  fi
}
step "1. training on $dev" train_step
step "2. the $dev checkpoint scored on $dev and on the CPU" eval_step
step "3. the same maps on $dev and on the CPU" predict_step
step "4. bench-train --device $dev" bench_step
step "5. the exported TorchScript module on $dev" export_step
if [ "${#failed[@]}" -gt 0 ]; then
  say "FAILED: ${failed[*]}; the log and figures are in $out"
  exit 1
fi
say "all checks held; figures in $out"
