#!/usr/bin/env bash
# Runs every test of d2reg on a fresh Debian 12 machine that has only the Rust toolchain.
# Installs what the tests need first: a Vulkan driver (Mesa's lavapipe, software Vulkan) for the
# GPU tests, when none is present. Under CI=true the GPU tests fail (rather than skip) when no
# adapter is found, so a missing driver cannot pass silently.
set -euo pipefail
cd "$(dirname "$0")/.."

have_vulkan_icd() {
  compgen -G '/usr/share/vulkan/icd.d/*.json' >/dev/null || compgen -G '/etc/vulkan/icd.d/*.json' >/dev/null
}

if ! have_vulkan_icd; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "== installing mesa-vulkan-drivers (lavapipe) for the GPU tests"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers >/dev/null
  elif command -v sudo >/dev/null 2>&1; then
    echo "== installing mesa-vulkan-drivers (lavapipe) for the GPU tests (sudo)"
    sudo apt-get update -qq
    sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers >/dev/null
  else
    echo "== no Vulkan driver and no way to install one: GPU tests will skip (or fail under CI=true)"
  fi
fi

# The funnel PNG test draws text with a TrueType font found at run time (d2reg ships none).
if [ ! -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && [ -z "${D2REG_FONT:-}" ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "== installing fonts-dejavu-core for the funnel PNG test"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq fonts-dejavu-core >/dev/null
  elif command -v sudo >/dev/null 2>&1; then
    echo "== installing fonts-dejavu-core for the funnel PNG test (sudo)"
    sudo apt-get update -qq
    sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq fonts-dejavu-core >/dev/null
  else
    echo "== no DejaVu font and no way to install one: the funnel PNG test will fail (set D2REG_FONT)"
  fi
fi

# Mesa's Vulkan loader warns on every device creation when this is unset (headless machines).
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --all-targets --quiet -- -D warnings
echo "== cargo test"
# lib, binary, integration tests, examples (built) and doctests; benches are run by hand.
cargo test --quiet
