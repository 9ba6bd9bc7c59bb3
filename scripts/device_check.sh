#!/usr/bin/env bash
# The real-GPU check, run on a lent device machine from the repository root, with .device/
# (made by scripts/device_kit.sh) carried there. It needs no Rust toolchain. It writes its logs
# to $OUT (or .device/out) and prints a summary:
#   1. the adapter d2reg picks headlessly (it must be the real GPU, not lavapipe);
#   2. the GPU tests (parity with the CPU twins, context, faults, batched funnels), with
#      D2REG_REQUIRE_GPU=1 so that a missing adapter fails instead of skipping;
#   3. linearize throughput on 10M and 1M data points, and the per-call cost at 10k and 100
#      points (the host round trip of issue 4: pose up, dispatch, partial sums back); then
#      10M points at 1, 4, 16 and 64 points per invocation;
#   4. `d2reg register --backend gpu` on the real scans, beside `--backend cpu`.
# A dry run here (lavapipe):
#   D2REG_CHECK_POINTS="100000 10000" D2REG_CHECK_PPT_POINTS=100000 bash scripts/device_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
kit=.device
out=${OUT:-$kit/out}
mkdir -p "$out"

# The Vulkan loader, where the machine has none (unpacking over an installed one is not needed).
if ! ldconfig -p | grep -q 'libvulkan.so.1 '; then
  for f in "$kit"/gl/*.deb; do dpkg -x "$f" /; done
  ldconfig
fi
if ! compgen -G '/usr/share/vulkan/icd.d/*.json' >/dev/null && ! compgen -G '/etc/vulkan/icd.d/*.json' >/dev/null; then
  export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
fi
if command -v nvidia-smi >/dev/null; then nvidia-smi -L 2>&1 | tee "$out/gpu.txt"; fi

# The test binaries read <build checkout>/../shared/data: give them that path here.
built=$(cat "$kit/paths")
shared="$(dirname "$built")/shared"
if [ ! -e "$built/../shared/data" ]; then
  if [ -e "$shared" ] && [ ! -L "$shared" ]; then
    echo "== $shared exists but holds no data/: the GPU tests would not find the scans" >&2
    exit 2
  fi
  mkdir -p "$built"
  ln -sfn "$(pwd)/$kit/shared" "$shared"
fi

export D2REG_REQUIRE_GPU=1 XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
status=0
for t in "$kit"/bin/gpu_* "$kit"/bin/funnel_batch; do
  name=$(basename "$t")
  if timeout 240 "$t" --test-threads 4 >"$out/test_$name.log" 2>&1; then r=ok; else r=FAILED; status=1; fi
  echo "test $name: $r ($(grep -E '^test result' "$out/test_$name.log" | tail -n1))"
done

# D2REG_CHECK_POINTS: the data sizes for headless (a dry run on lavapipe wants smaller ones).
for n in ${D2REG_CHECK_POINTS:-10000000 1000000 10000 100}; do
  timeout 120 "$kit/bin/headless" "$n" >"$out/headless_$n.txt" 2>&1 || status=1
done
# Points per invocation on 10M points (the backend's own choice is 39 there): the sweep says
# whether a GPU wants shorter loops and more workgroups than the default gives it.
for ppt in ${D2REG_CHECK_PPT:-1 4 16 64}; do
  n=${D2REG_CHECK_PPT_POINTS:-10000000}
  timeout 120 "$kit/bin/headless" "$n" "$ppt" >"$out/headless_${n}_ppt$ppt.txt" 2>&1 || status=1
done
grep -h -E '"name"|"backend"|"driver"' "$out"/headless_*.txt | sort -u
for f in "$out"/headless_*.txt; do
  grep -h '^linearize' "$f" | sed "s|^|$(basename "$f" .txt): |"
done

s=$kit/shared/data
for be in gpu cpu; do
  for pair in "stanford_bunny/bun045.ply stanford_bunny/bun000.ply" "small_gicp/source.ply small_gicp/target.ply"; do
    set -- $pair
    timeout 120 "$kit/bin/d2reg" register "$s/$1" "$s/$2" --backend "$be" --json "$out/register_${be}_$(basename "$1" .ply).json" \
      >"$out/register_${be}_$(basename "$1" .ply).txt" 2>&1 || status=1
    echo "register $be $1: $(grep -E '^(backend|timings)' "$out/register_${be}_$(basename "$1" .ply).txt" | tr '\n' ' ')"
  done
done
exit $status
