#!/usr/bin/env bash
# Install dhmlite into ./.venv.   ./setup.sh          the toolkit
#                                  ./setup.sh --dev    the toolkit and the dev extras (tests)
# Environment: PYTHON (default python3, must be >= 3.11); DHMLITE_TORCH (default 2.13.0).
set -euo pipefail
cd "$(dirname "$0")"
extras=""
[ "${1:-}" = "--dev" ] && extras="[dev]"
PY=${PYTHON:-python3}

die() { echo "setup.sh: $*" >&2; exit 1; }

command -v "$PY" >/dev/null || die "no $PY found; install Python >= 3.11 (or set PYTHON=/path/to/python3.11)"
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || die "$("$PY" -V 2>&1) is too old: dhmlite needs Python >= 3.11 (set PYTHON=/path/to/python3.11)"

# Open3D's Linux wheels link against system libraries that a headless machine may lack
# (ImportError: libusb-1.0.so.0: cannot open shared object file).
if [ "$(uname -s)" = Linux ]; then
  missing=""
  for pair in libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libX11.so.6:libx11-6 libgomp.so.1:libgomp1; do
    ldconfig -p 2>/dev/null | grep -q "${pair%%:*}" || missing="$missing ${pair##*:}"
  done
  if [ -n "$missing" ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      echo "setup.sh: installing system libraries Open3D needs:$missing"
      apt-get install -y -qq $missing >/dev/null 2>&1 \
        || { apt-get update -qq && apt-get install -y -qq $missing >/dev/null; } \
        || die "apt-get could not install$missing; install them, then rerun ./setup.sh"
    else
      die "Open3D needs the system libraries$missing. Run: sudo apt-get install -y$missing
  (Fedora: sudo dnf install libusb1 mesa-libGL libX11 libgomp), then rerun ./setup.sh"
    fi
  fi
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv || die "could not create .venv (Debian: apt-get install python3-venv)"
pip() { .venv/bin/python -m pip --disable-pip-version-check -q "$@"; }
# torch first, pinned, so that pip never resolves a bare `torch` to a multi-GB CUDA build.
# Elsewhere, a CPU build comes from PyTorch's CPU wheel index (README, "Installing").
pip install "torch==${DHMLITE_TORCH:-2.13.0}" || die "could not install torch==${DHMLITE_TORCH:-2.13.0} (see README, Installing)"
pip install -e ".$extras" || die "pip could not install dhmlite$extras"
.venv/bin/python -c "import open3d, pymeshlab, igl, trimesh, kornia, skimage" \
  || die "the dependencies installed but do not import (see the error above)"
echo "setup.sh: ready. Run .venv/bin/dhmlite --help"
