# Shared set-up for scripts/run.sh and scripts/test.sh (sourced, not run).
# Installs what vlink needs on a Debian or Ubuntu machine when it is missing: a C toolchain,
# the Rust toolchain, and (as the project grows) the system libraries listed below.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

say() { printf '[vlink] %s\n' "$*" >&2; }

if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi

# Debian packages the build needs.
# OpenCV 4.6 for PnP and hand-eye (its Rust bindings are generated with libclang at build
# time); the AprilTag C sources come vendored with the apriltag crate.
# libssl-dev: the ROS 1 client's HTTP library links OpenSSL (it speaks only plain http).
APT_PACKAGES=(build-essential pkg-config ca-certificates curl libopencv-dev clang libclang-dev libssl-dev)

apt_updated=0
apt_install() {
  if ! command -v apt-get >/dev/null 2>&1; then
    say "missing packages ($*) and no apt-get: install them by hand"
    exit 1
  fi
  if [ "$apt_updated" -eq 0 ]; then
    say "apt-get update"
    $SUDO apt-get update -qq
    apt_updated=1
  fi
  say "apt-get install $*"
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

ensure_apt_packages() {
  local missing=()
  for p in "$@"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  # A machine with a working C compiler and pkg-config does not need build-essential itself.
  if command -v cc >/dev/null 2>&1 && command -v make >/dev/null 2>&1; then
    missing=("${missing[@]/build-essential}")
  fi
  local wanted=()
  for p in "${missing[@]}"; do [ -n "$p" ] && wanted+=("$p"); done
  if [ "${#wanted[@]}" -gt 0 ]; then apt_install "${wanted[@]}"; fi
}

ensure_rust() {
  if ! command -v cargo >/dev/null 2>&1 && [ -f "$HOME/.cargo/env" ]; then
    # shellcheck disable=SC1091
    . "$HOME/.cargo/env"
  fi
  if ! command -v cargo >/dev/null 2>&1; then
    say "no Rust toolchain: installing rustup (stable, minimal profile)"
    if curl -fsSL https://sh.rustup.rs -o /tmp/rustup-init.sh; then
      sh /tmp/rustup-init.sh -y --profile minimal --component rustfmt,clippy >/dev/null
      # shellcheck disable=SC1091
      . "$HOME/.cargo/env"
    else
      say "rustup is out of reach; trying Debian's cargo"
      apt_install cargo rustc rustfmt rust-clippy || true
    fi
  fi
  command -v cargo >/dev/null 2>&1 || { say "no cargo after set-up: install Rust 1.85 or newer"; exit 1; }
  local v
  v="$(rustc --version | awk '{print $2}')"
  if [ "$(printf '%s\n%s\n' "1.85.0" "$v" | sort -V | head -n1)" != "1.85.0" ]; then
    if command -v rustup >/dev/null 2>&1; then
      say "Rust $v is older than 1.85: updating"
      rustup update stable >/dev/null
    else
      say "Rust $v is older than 1.85, which vlink needs: install a newer toolchain"
      exit 1
    fi
  fi
}

ensure_rust_components() {
  if command -v rustup >/dev/null 2>&1; then
    for c in rustfmt clippy; do
      rustup component list --installed 2>/dev/null | grep -q "^$c" || rustup component add "$c" >/dev/null 2>&1 || true
    done
  fi
}

# The web console: Node.js and npm build it (web/build.mjs); its packages come from npm by name
# and version (web/package-lock.json).
ensure_node() {
  local want=()
  command -v node >/dev/null 2>&1 || want+=(nodejs)
  command -v npm >/dev/null 2>&1 || want+=(npm)
  if [ "${#want[@]}" -gt 0 ]; then apt_install "${want[@]}"; fi
  ensure_node20
}

# Node.js 20 or newer (the browser tests' playwright-core refuses older ones; Debian 12 and
# Ubuntu 24.04 ship 18). When the machine's is older, Node.js 22's official build comes from the
# npm registry (the package node-linux-<arch>) into ~/.cache/vlink/node and goes first on PATH.
ensure_node20() {
  local major
  major="$(node -p 'process.versions.node.split(".")[0]' 2>/dev/null || echo 0)"
  if [ "$major" -ge 20 ]; then return 0; fi
  local arch
  case "$(uname -m)" in
    x86_64) arch=x64 ;;
    aarch64 | arm64) arch=arm64 ;;
    *)
      say "Node.js $(node --version) is older than 20 and there is no Node.js build for $(uname -m) to fetch: install Node.js 20 or newer"
      exit 1
      ;;
  esac
  local dir="${XDG_CACHE_HOME:-$HOME/.cache}/vlink/node"
  local bin="$dir/node_modules/node-linux-$arch/bin"
  if [ ! -x "$bin/node" ]; then
    say "Node.js $(node --version) is older than 20: fetching Node.js 22 (node-linux-$arch) from the npm registry"
    mkdir -p "$dir"
    npm install --prefix "$dir" --no-audit --no-fund "node-linux-$arch@22" >/dev/null
  fi
  export PATH="$bin:$PATH"
  say "using Node.js $(node --version) from $bin"
}

# Installs the web console's npm packages when the lock file changed, then builds web/dist.
build_web() {
  ensure_node
  local stamp="web/node_modules/.vlink-lock"
  if [ ! -f "$stamp" ] || ! cmp -s web/package-lock.json "$stamp"; then
    say "npm ci (web/)"
    (cd web && npm ci --no-audit --no-fund --loglevel=error)
    cp web/package-lock.json "$stamp"
  fi
  say "building the web console (web/dist)"
  node web/build.mjs
}

# Debian's Chromium, for the browser tests.
ensure_chromium() {
  if [ -z "${CHROMIUM:-}" ] && [ ! -x /usr/bin/chromium ]; then apt_install chromium; fi
}

# A test tool's pinned Python packages in a virtual environment of their own in ~/.cache/vlink,
# made with Debian's python3 and python3-venv (installed when missing):
# ensure_venv NAME CHECK PACKAGE... makes ~/.cache/vlink/NAME unless its python runs CHECK (a
# Python statement), installs the packages, and fails the run when CHECK still fails.
ensure_venv() {
  local name="$1" check="$2"
  shift 2
  local venv="${XDG_CACHE_HOME:-$HOME/.cache}/vlink/$name"
  if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c "$check" >/dev/null 2>&1; then return 0; fi
  local py=/usr/bin/python3
  [ -x "$py" ] || py="$(command -v python3 || true)"
  if [ -z "$py" ] || ! "$py" -c 'import ensurepip, venv' >/dev/null 2>&1; then
    apt_install python3 python3-venv
    py=/usr/bin/python3
  fi
  say "installing $* into $venv"
  rm -rf "$venv"
  "$py" -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check "$@"
  "$venv/bin/python" -c "$check" || { say "$name did not install"; exit 1; }
}

# schemathesis (the API fuzzer of the test command), pinned.
SCHEMATHESIS_VERSION=4.32.5
ensure_schemathesis() {
  ensure_venv "schemathesis-$SCHEMATHESIS_VERSION" 'import schemathesis' "schemathesis==$SCHEMATHESIS_VERSION"
  SCHEMATHESIS="${XDG_CACHE_HOME:-$HOME/.cache}/vlink/schemathesis-$SCHEMATHESIS_VERSION/bin/schemathesis"
  [ -x "$SCHEMATHESIS" ] || { say "schemathesis did not install"; exit 1; }
}

# Python's MCAP reader with its Foxglove (protobuf) decoder, pinned, for tests/recordings: the
# reader a robotics engineer's own scripts use, not vlink's.
MCAP_PY_PACKAGES=(mcap==1.6.0 mcap-protobuf-support==0.6.0 protobuf==7.37.1 lz4==4.4.5 zstandard==0.26.0)
ensure_mcap_python() {
  ensure_venv mcap-py-1 'import mcap_protobuf.decoder' "${MCAP_PY_PACKAGES[@]}"
  MCAP_PYTHON="${XDG_CACHE_HOME:-$HOME/.cache}/vlink/mcap-py-1/bin/python"
}

setup() {
  ensure_apt_packages "${APT_PACKAGES[@]}"
  ensure_rust
  build_web
}
