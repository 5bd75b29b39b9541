#!/usr/bin/env bash
# The whole test suite from a clean clone: installs what it needs, then runs everything.
# The README's test command; .ci/run calls exactly this. Needs root for apt-get and for the
# VM that gives the live tests real SocketCAN (see tests/vcan/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: systemd-analyze (the unit checks), mosquitto (the fusion service's MQTT
# path, against a real broker); the VM's own packages are installed
# by tests/vcan/setup_vm.sh.
need=()
command -v systemd-analyze >/dev/null || need+=(systemd)
command -v canplayer >/dev/null || need+=(can-utils)
command -v mosquitto >/dev/null || [ -x /usr/sbin/mosquitto ] || need+=(mosquitto)
# headless Chromium and its driver: the map page's browser test (tests/test_fusion_page_browser.py)
command -v chromium >/dev/null || need+=(chromium)
command -v chromedriver >/dev/null || need+=(chromium-driver)
# a C compiler and Python's headers: the detection's compiled kernels (agent/detect/_kernels.c;
# a test fails if the install could not build them)
command -v gcc >/dev/null || need+=(gcc)
[ -f "$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["include"])')/Python.h" ] ||
    need+=(python3-dev)
if [ ${#need[@]} -gt 0 ]; then
    echo "== apt-get install ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
fi

echo "== python packages"
python3 -m venv .venv
.venv/bin/pip install --quiet --disable-pip-version-check -e '.[test]'

echo "== ruff"
.venv/bin/ruff check agent tests dbc
.venv/bin/ruff format --check agent tests dbc

echo "== pytest (host)"
.venv/bin/pytest -q -m "not vcan"

echo "== pytest (real SocketCAN, inside a VM: tests/vcan)"
bash tests/vcan/run_vm_tests.sh
