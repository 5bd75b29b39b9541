#!/usr/bin/env bash
# The whole test suite from a clean clone: installs what it needs, then runs everything.
# The README's test command; .ci/run calls exactly this. Needs root for apt-get and for the
# VM that gives the live tests real SocketCAN (see tests/vcan/README.md).
set -uo pipefail
cd "$(dirname "$0")/.."

# PARKAGENT_RUN_INSTALL=0 skips the installation (tests/test_run_sh.py runs the stages
# with stand-ins); without it nothing below can run, so a failed install stops here.
if [ "${PARKAGENT_RUN_INSTALL:-1}" != 0 ]; then
    # System packages: systemd-analyze (the unit checks), mosquitto (the fusion service's MQTT
    # path, against a real broker); the VM's own packages are installed
    # by tests/vcan/setup_vm.sh.
    need=()
    command -v systemd-analyze >/dev/null || need+=(systemd)
    command -v canplayer >/dev/null || need+=(can-utils)
    command -v mosquitto >/dev/null || [ -x /usr/sbin/mosquitto ] || need+=(mosquitto)
    # headless Chromium and its driver: the map page's browser test
    # (tests/test_fusion_page_browser.py)
    command -v chromium >/dev/null || need+=(chromium)
    command -v chromedriver >/dev/null || need+=(chromium-driver)
    # a C compiler and Python's headers: the detection's compiled kernels (agent/detect/_kernels.c;
    # a test fails if the install could not build them)
    command -v gcc >/dev/null || need+=(gcc)
    [ -f "$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["include"])')/Python.h" ] ||
        need+=(python3-dev)
    if [ ${#need[@]} -gt 0 ]; then
        echo "== apt-get install ${need[*]}"
        apt-get update -qq || exit 1
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" ||
            exit 1
    fi

    echo "== python packages"
    python3 -m venv .venv || exit 1
    .venv/bin/pip install --quiet --disable-pip-version-check -e '.[test]' || exit 1
fi

# Every stage runs even when an earlier one failed (a lint error must not hide a broken
# live test); the failures are listed at the end and the exit status is non-zero.
failed=()
stage() {
    local name=$1
    shift
    echo "== $name"
    local t0=$SECONDS
    if "$@"; then
        echo "== $name: ok ($((SECONDS - t0)) s)"
    else
        local rc=$?
        echo "== $name: FAILED (exit $rc, $((SECONDS - t0)) s)"
        failed+=("$name (exit $rc)")
    fi
}

stage "ruff check" .venv/bin/ruff check agent tests dbc
stage "ruff format" .venv/bin/ruff format --check agent tests dbc
stage "pytest (host)" .venv/bin/pytest -q -m "not vcan"
stage "pytest (real SocketCAN, inside a VM: tests/vcan)" bash tests/vcan/run_vm_tests.sh

if [ ${#failed[@]} -gt 0 ]; then
    echo "== FAILED: ${#failed[@]} stage(s):"
    printf '   %s\n' "${failed[@]}"
    exit 1
fi
echo "== all stages passed"
