#!/usr/bin/env bash
# Runs every test of d2reg on a fresh Debian 12 machine that has only the Rust toolchain.
# Installs what the tests need first, when missing: a Vulkan driver (Mesa's lavapipe, software
# Vulkan) for the GPU tests and a TrueType font for the funnel PNG test. Under CI=true, or once
# lavapipe is installed, the GPU tests fail (rather than skip) when no adapter is found, so a
# missing or broken driver cannot pass silently.
set -euo pipefail
cd "$(dirname "$0")/.."

# Lavapipe's ICD in particular: another vendor's ICD file says nothing about a device being there.
have_lavapipe_icd() {
  compgen -G '/usr/share/vulkan/icd.d/lvp_icd*.json' >/dev/null || compgen -G '/etc/vulkan/icd.d/lvp_icd*.json' >/dev/null
}

# apt_install PACKAGE WHY: installs a Debian package as root, or through sudo, or says why not.
apt_install() {
  local sudo=""
  if [ "$(id -u)" != 0 ]; then
    # -n: never wait for a password (a developer's machine); a refusal is reported below.
    if command -v sudo >/dev/null 2>&1; then sudo="sudo -n"; else
      echo "== cannot install $1 (not root, no sudo): $2 will fail or skip"; return 0
    fi
  fi
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "== cannot install $1 (no apt-get): $2 will fail or skip"; return 0
  fi
  echo "== installing $1 for $2"
  if ! { $sudo apt-get update -qq && $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$1" >/dev/null; }; then
    echo "== installing $1 failed: $2 will fail or skip"
  fi
}

have_lavapipe_icd || apt_install mesa-vulkan-drivers "the GPU tests (lavapipe, software Vulkan)"
# With lavapipe installed an adapter must be found: from here on a GPU test that finds none fails
# instead of skipping, whether or not the runner sets CI=true (outside CI, D2REG_REQUIRE_GPU=0
# opts out; under CI=true the GPU tests are required regardless).
if have_lavapipe_icd && [ -z "${D2REG_REQUIRE_GPU:-}" ]; then
  export D2REG_REQUIRE_GPU=1
fi
echo "== GPU tests: D2REG_REQUIRE_GPU=${D2REG_REQUIRE_GPU:-unset}, CI=${CI:-unset} (CI=true or D2REG_REQUIRE_GPU=1: a missing adapter fails the GPU tests)"
# The official Rust images' minimal profile has neither rustfmt nor clippy.
for component in rustfmt clippy; do
  if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1 && command -v rustup >/dev/null 2>&1; then
    echo "== rustup component add $component"
    rustup component add "$component"
  fi
done
# The funnel PNG test draws text with a TrueType font found at run time (d2reg ships none).
if [ ! -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && [ -z "${D2REG_FONT:-}" ]; then
  apt_install fonts-dejavu-core "the funnel PNG test"
fi

# Mesa's Vulkan loader warns on every device creation when this is unset (headless machines).
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --all-targets --quiet -- -D warnings
echo "== cargo clippy --no-default-features (the library without the CLI, PNG and LAS dependencies)"
cargo clippy --all-targets --no-default-features --quiet -- -D warnings
echo "== the readers without the las feature (LAS/LAZ refused with an error naming the feature)"
cargo test --no-default-features --test io_errors --quiet
echo "== cargo doc -D warnings (broken or private intra-doc links)"
RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --quiet
echo "== cargo test"
# lib, binary, integration tests, examples (built) and doctests; benches are run by hand.
cargo test --quiet
echo "== examples/embed (an application's own wgpu device handed to d2reg; fails if it misses)"
# Exit status 2: no adapter; an error when a GPU is required, else a skip. Any other failure
# (a missed motion) is an error either way.
ci="${CI:-}"
embed=0
cargo run --quiet --example embed || embed=$?
if [ "$embed" = 2 ] && ! { [ "${D2REG_REQUIRE_GPU:-}" = 1 ] || [ "${ci,,}" = true ] || [ "$ci" = 1 ]; }; then
  echo "== examples/embed: no adapter here (not required): skipped"
elif [ "$embed" != 0 ]; then
  echo "== examples/embed failed (exit status $embed)"
  exit 1
fi

# The Python package: the extension crate is linted, built into a wheel (maturin, dev profile
# with the library optimised; see Cargo.toml), installed into a virtual environment with pytest,
# and tested against the command line built above; then the wheel alone is installed into a
# second, fresh environment, where the README's example runs.
echo "== Python package (python/): clippy, wheel, pytest, fresh-environment install"
if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
  apt_install python3-venv "the Python package's tests"
fi
py_env=target/py-test
if [ ! -x "$py_env/bin/python" ]; then
  python3 -m venv "$py_env"
fi
"$py_env/bin/python" -m pip install --quiet --upgrade pip
"$py_env/bin/python" -m pip install --quiet "maturin>=1.9,<2" "pytest>=7" "numpy>=1.21" "ray>=2.9"
export PYO3_PYTHON="$PWD/$py_env/bin/python"
cargo clippy -p d2reg-python --all-targets --quiet -- -D warnings
rm -rf target/wheels
(cd python && "../$py_env/bin/maturin" build --quiet --profile dev --interpreter "../$py_env/bin/python" --out ../target/wheels)
wheel=$(ls target/wheels/d2reg-*.whl)
"$py_env/bin/python" -m pip install --quiet --force-reinstall --no-deps "$wheel"
# Ray runs locally in the multiway test (ray.init(num_cpus=2)); required here, not skipped.
D2REG_REQUIRE_RAY=1 D2REG_CLI="$PWD/target/debug/d2reg" "$py_env/bin/python" -m pytest -q python/tests
fresh=target/py-fresh
rm -rf "$fresh"
python3 -m venv "$fresh"
"$fresh/bin/python" -m pip install --quiet "$wheel"
# The first ```python block of python/README.md, run as a new user would, from the checkout's
# root (its paths are relative to it).
awk '/^```python$/{on=1; next} /^```$/{if (on) exit} on' python/README.md > target/readme_example.py
"$fresh/bin/python" target/readme_example.py
echo "== Python package: ok ($wheel)"
