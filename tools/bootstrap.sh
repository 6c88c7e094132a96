#!/usr/bin/env bash
# Create the project environment on a fresh Debian/Ubuntu machine: system packages + .venv (Python 3.12).
# Called by `make` when .venv is missing or the lock file changed; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

# 1. Debian packages: Open3D needs libusb, MuJoCo renders offscreen with OSMesa (EGL as an option),
#    torchcodec decodes through FFmpeg's libraries, espeak-ng speaks instructions offline.
APT_PACKAGES="libusb-1.0-0 libosmesa6 libegl-mesa0 libgl1-mesa-dri ffmpeg espeak-ng"
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
APT_UPDATED=""
apt_install() {  # apt_install PKG...: install Debian packages (one `apt-get update` per run)
  [ -n "$APT_UPDATED" ] || { $SUDO apt-get update -qq; APT_UPDATED=1; }
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "$@" >/dev/null
}
missing=""
for p in $APT_PACKAGES; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  echo "bootstrap: installing Debian packages:$missing"
  apt_install $missing
fi

# 2. Python 3.12 (lerobot 0.6 needs >= 3.12). pyenv's shim may not resolve: ask pyenv for the real path.
PY=""
if command -v pyenv >/dev/null 2>&1; then
  for v in $(ls "$(pyenv root)/versions" 2>/dev/null | grep -E '^3\.12(\.|$)' | sort -V -r); do
    cand="$(pyenv root)/versions/$v/bin/python3.12"; [ -x "$cand" ] && { PY="$cand"; break; }
  done
fi
if [ -z "$PY" ]; then
  for cand in python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; assert sys.version_info[:2]==(3,12)' 2>/dev/null; then
      PY="$(command -v "$cand")"; break
    fi
  done
fi
# Neither: the distribution's own python3.12 where it has one (Ubuntu 24.04).
if [ -z "$PY" ] && command -v apt-cache >/dev/null 2>&1; then
  [ -n "$APT_UPDATED" ] || { $SUDO apt-get update -qq; APT_UPDATED=1; }  # cleared lists would hide it
fi
if [ -z "$PY" ] && command -v apt-cache >/dev/null 2>&1 && apt-cache show python3.12 >/dev/null 2>&1; then
  echo "bootstrap: installing python3.12 from apt"
  apt_install python3.12 python3.12-venv
  PY="$(command -v python3.12 || true)"
fi
[ -n "$PY" ] || { echo "bootstrap: error: Python 3.12 not found (install it, e.g. 'pyenv install 3.12')" >&2; exit 1; }
echo "bootstrap: using $PY"

# 3. uv, in a small tools venv of its own (it caches wheels, so repeat installs are fast). A Debian
#    python3.12 makes venvs only with its python3.12-venv package (ensurepip): installed when missing.
if [ ! -x .tools/bin/uv ]; then
  if ! "$PY" -m venv .tools 2>/dev/null; then
    rm -rf .tools
    case "$PY" in /usr/bin/*) echo "bootstrap: installing python3.12-venv"; apt_install python3.12-venv ;; esac
    "$PY" -m venv .tools
  fi
  .tools/bin/pip install -q "uv>=0.5,<1"
fi

# 4. The project environment, exactly as locked, with every module compiled to bytecode now: Python
#    never writes .pyc files where PYTHONDONTWRITEBYTECODE is set (it is on these machines), and then
#    each new process recompiles torch + lerobot from source: measured 32 s vs 14.5 s (18.8 vs 7.3 CPU-s)
#    for `import torch, lerobot.datasets.lerobot_dataset`, in every worker, CLI call and test subprocess.
UV_PYTHON="$PY" .tools/bin/uv sync --frozen --compile-bytecode
echo "bootstrap: environment ready in .venv (any2policy CLI: .venv/bin/any2policy)"
