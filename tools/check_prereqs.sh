#!/usr/bin/env bash
# System prerequisites of `make setup` that pip cannot provide. Fails with what is missing and how
# to get it; installs the Debian package libusb-1.0-0 (needed by open3d) itself when run as root.
set -euo pipefail
PYTHON="${1:-python3.11}"
missing=0
if ! command -v "$PYTHON" >/dev/null 2>&1; then
  echo "setup: error: $PYTHON not found. Install Python 3.11 (Debian/Ubuntu: apt-get install python3.11 python3.11-venv python3.11-dev; or pyenv install 3.11), or run make setup PYTHON=/path/to/python3.11" >&2
  missing=1
elif ! "$PYTHON" -c 'import sys, venv, sysconfig, os; assert sys.version_info[:2] == (3, 11); assert os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h"))' 2>/dev/null; then
  echo "setup: error: $PYTHON must be Python 3.11 with venv and its C headers (Debian/Ubuntu: apt-get install python3.11-venv python3.11-dev)" >&2
  missing=1
fi
for compiler in cc c++; do
  if ! command -v "$compiler" >/dev/null 2>&1; then
    echo "setup: error: no C/C++ compiler ($compiler) found; building medor_msgs needs one (Debian/Ubuntu: apt-get install build-essential)" >&2
    missing=1
  fi
done
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing libusb-1.0-0 (needed by open3d) with apt-get"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: error: the system library libusb-1.0 (needed by open3d) is missing: run 'sudo apt-get install libusb-1.0-0' (Debian/Ubuntu) and make setup again" >&2
    missing=1
  fi
fi
exit "$missing"
