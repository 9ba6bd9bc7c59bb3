#!/usr/bin/env bash
# Prepares, on a machine with the Rust toolchain, what a check on a real GPU needs on a machine
# that has a GPU but no Rust toolchain and no package registry (the device machines some tasks
# of this project are lent). Everything goes into .device/ (ignored by git), which the check
# carries there:
#   .device/bin/     the GPU test binaries, `headless` and the `d2reg` command, stripped
#   .device/gl/      the Vulkan loader (Debian packages, unpacked there)
#   .device/shared/  the scans the GPU tests and the register runs read
#   .device/paths    where the test binaries expect the scans (baked in at compile time)
# Then scripts/device_check.sh runs on the device machine, from the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."
kit=.device
exclude=$(git rev-parse --git-path info/exclude)
mkdir -p "$(dirname "$exclude")"
grep -qx "/$kit/" "$exclude" 2>/dev/null || echo "/$kit/" >>"$exclude"
rm -rf "$kit"
mkdir -p "$kit/bin" "$kit/gl" "$kit/shared/data/small_gicp" "$kit/shared/data/stanford_bunny"

echo "== building (release)"
cargo build --release --bin d2reg --example headless
# The GPU test binaries: the paths come from cargo's JSON messages.
tests=$(cargo test --release --no-run --message-format=json \
  --test gpu_parity --test gpu_context --test gpu_faults --test gpu_layout --test funnel_batch |
  python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["profile"]["test"]:
        print(m["executable"])')
target=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
strip -o "$kit/bin/d2reg" "$target/release/d2reg"
strip -o "$kit/bin/headless" "$target/release/examples/headless"
for t in $tests; do
  name=$(basename "$t" | sed 's/-[0-9a-f]*$//')
  strip -o "$kit/bin/$name" "$t"
done

echo "== scans"
data=../shared/data
cp "$data"/small_gicp/{source.ply,target.ply,T_target_source.txt} "$kit/shared/data/small_gicp/"
cp "$data"/stanford_bunny/{bun000.ply,bun045.ply,bun315.ply,bun.conf} "$kit/shared/data/stanford_bunny/"
# The tests read $CARGO_MANIFEST_DIR/../shared/data, with the directory of this build baked in.
echo "$(pwd)" >"$kit/paths"

echo "== Vulkan loader"
o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
mkdir -p /tmp/amd64/partial
# shellcheck disable=SC2086
apt-get $o update -qq
# shellcheck disable=SC2086
(cd "$kit/gl" && apt-get $o download -qq libvulkan1)

du -sh "$kit"/*
echo "== ready: run scripts/device_check.sh on the device machine, carrying $kit"
