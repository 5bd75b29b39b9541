#!/usr/bin/env bash
# Run the vcan tests on REAL SocketCAN on a host whose kernel has no CAN: boot Debian's kernel
# once under QEMU (virtme-ng, host root shared read-only over 9p), bring up vcan0 inside, run
# one command, hand back its stdout, stderr and exit code.
#
#   tests/vcan/run_vm_tests.sh                    # pytest tests/vcan -q, in the VM
#   tests/vcan/run_vm_tests.sh -x -k smoke tests/vcan   # other pytest arguments
#   tests/vcan/run_vm_tests.sh --exec 'candump -n 1 vcan0 & cansend vcan0 123#00; wait'
#
# Exit code: the inner command's (pytest's), 124 when the time limit hit, 90 when vcan could
# not be set up in the guest, 2 for a usage error, 1 when the host-side setup failed.
#
# Works from any clone: paths are taken from this file's location. The command runs in the
# repo root inside the guest; pytest runs with <repo>/.venv/bin/python, which must exist.
#
# Environment (all optional):
#   PARKAGENT_VM_TIMEOUT  whole VM run, boot included, in seconds (default 1800)
#   PARKAGENT_VM_CPUS     guest vCPUs (default 2)
#   PARKAGENT_VM_MEMORY   guest memory (default 2G; heavy imports need well over 1G)
#   PARKAGENT_VM_SETUP    0 to skip tests/vcan/setup_vm.sh (default 1: run it, ~1 s when done)
#   PARKAGENT_VM_KVM      1 to try KVM (default 0: here a KVM guest hangs after decompression)
#   PARKAGENT_VM_VERBOSE  1 to show the guest kernel's console
#   PARKAGENT_VM_APPEND   guest kernel command line (default: noxsave and a modprobe.blacklist,
#                         see below)
#   CI, PYTEST_ADDOPTS, PARKAGENT_* are passed into the guest (the guest does not inherit the
#   host environment).
set -uo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd -P)
repo=$(cd "$here/../.." && pwd -P)
cache=${PARKAGENT_VM_CACHE:-/var/cache/parkagent-vm}
limit=${PARKAGENT_VM_TIMEOUT:-1800}
cpus=${PARKAGENT_VM_CPUS:-2}
memory=${PARKAGENT_VM_MEMORY:-2G}

say() { printf 'run_vm_tests: %s\n' "$*" >&2; }
ms() { date +%s%N | cut -b1-13; }

cmd=()
if [ "${1:-}" = --exec ]; then
    [ $# -eq 2 ] || {
        say "usage: $0 --exec 'SHELL COMMAND'   or   $0 [PYTEST ARGS...]"
        exit 2
    }
    shell_cmd=$2
else
    # One process, the tests in order: the daemon-heavy modules start their daemon early
    # (conftest.py's prestart) so its minute of imports overlaps the tests before them.
    # pytest-xdist works too (-n 2 --dist loadfile: each worker on its own vcan interface),
    # but under software emulation on a shared 2-core host two workers made the run slower
    # (990 s against 870 s) and starved a daemon's start past 400 s.
    [ $# -gt 0 ] || set -- tests/vcan -q
    py=$repo/.venv/bin/python
    [ -x "$py" ] || {
        say "no $py: create the project venv first"
        exit 1
    }
    cmd=("$py" -m pytest "$@")
    shell_cmd=$(printf '%q ' "${cmd[@]}")
fi

t_start=$(ms)
if [ "${PARKAGENT_VM_SETUP:-1}" != 0 ]; then
    "$here/setup_vm.sh" || {
        say "host setup failed"
        exit 1
    }
fi
t_setup=$(ms)
[ -r "$cache/vm.env" ] || {
    say "no $cache/vm.env: run $here/setup_vm.sh (as root) first"
    exit 1
}
# shellcheck disable=SC1091
. "$cache/vm.env"

# The job file must exist before boot: the guest's /tmp is an overlay over the host's /tmp
# as it was when the guest mounted it.
work=$(mktemp -d /tmp/parkagent-vm.XXXXXX)
trap 'rm -rf "$work"' EXIT
inner_limit=$((limit > 240 ? limit - 120 : limit / 2))
{
    echo "cd $(printf '%q' "$repo") || exit 91"
    # Only these cross into the guest; it starts from a clean environment.
    for name in $(compgen -e); do
        case $name in
        CI | PYTEST_ADDOPTS | PARKAGENT_*) echo "export $name=$(printf '%q' "${!name}")" ;;
        esac
    done
    echo "export PARKAGENT_IN_VM=1 PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1"
    # A time limit inside too, so that a hung test still prints pytest's output and 124
    # comes back through virtme-ng, instead of the host killing QEMU mid-run.
    echo "exec timeout -k 10 $inner_limit bash -c $(printf '%q' "$shell_cmd")"
} >"$work/job.sh"

kvm=(--disable-kvm)
[ "${PARKAGENT_VM_KVM:-0}" = 1 ] && kvm=()
# udev in the guest would autoload drivers for QEMU's emulated q35 board (kvm, ahci/libata,
# cdrom, watchdogs, crypto) that the tests never use; under software emulation that costs about
# 10 of the ~25 s boot. modprobe.blacklist is read by kmod, so only these aliases are refused.
blacklist=kvm,kvm_amd,kvm_intel,ccp,irqbypass,ahci,libahci,libata,sr_mod,cdrom,sg,psmouse
blacklist+=,pcspkr,i2c_i801,lpc_ich,iTCO_wdt,i6300esb,intel_pmc_bxt,evdev,serio_raw,button
blacklist+=,aesni_intel,ghash_clmulni_intel,sha512_ssse3,sha256_ssse3,sha1_ssse3,crc32_pclmul
blacklist+=,crct10dif_pclmul,crc32c_intel,qemu_fw_cfg
# noxsave: without KVM, QEMU 7.2's TCG emulation of AVX2 breaks numpy 2.x's vectorised
# argsort (x86-simd-sort): wrong permutations, then a SIGSEGV in the detector (exit 139).
# With XSAVE off the guest kernel hides AVX from user space and numpy takes its SSE paths.
# tests/vcan/conftest.py checks argsort first and stops with a clear message if it is wrong.
append=${PARKAGENT_VM_APPEND-noxsave modprobe.blacklist=$blacklist}
append_opt=()
[ -n "$append" ] && append_opt=(--append "$append")
verbose=()
[ "${PARKAGENT_VM_VERBOSE:-0}" = 1 ] && verbose=(--verbose)

say "booting $VM_KVER (${cpus} vCPU, $memory, limit ${limit} s): $shell_cmd"
# --force-9p: Debian 12's qemu ships the old C virtiofsd, which fails here after ~3.5 s of
#   retries; 9p is what virtme-ng falls back to anyway.
# --overlay-rwdir: the command may write into the repo (pytest cache, outputs); the writes
#   stay in the guest and the host's clone is not touched.
# The pipes are not decoration: QEMU opens /proc/self/fd/1 and /2 as files with O_TRUNC, so a
#   regular file as stdout would be truncated (a CI log loses everything before the VM) and
#   stdout and stderr would overwrite each other when both go to one file.
PATH=$VM_TOOLS_BIN:$PATH timeout -k 15 "$limit" \
    "$VM_VNG" "${kvm[@]}" --force-9p --user root --name parkagent-vm \
    --cpus "$cpus" --memory "$memory" \
    --overlay-rwdir "$repo" --cwd "$repo" "${append_opt[@]}" "${verbose[@]}" \
    --run "$VM_KERNEL" \
    --exec "bash $(printf '%q' "$here/inside.sh") $(printf '%q' "$work/job.sh")" \
    </dev/null 2> >(cat >&2) | cat
rc=${PIPESTATUS[0]}
t_end=$(ms)
# Let the stderr copy finish before our last words.
sleep 0.2
if [ "$rc" = 124 ] || [ "$rc" = 137 ]; then
    say "TIME LIMIT: the command ran over ${inner_limit} s in the guest, or the whole VM run" \
        "over ${limit} s (PARKAGENT_VM_TIMEOUT sets both)"
    rc=124
fi
say "exit code $rc; setup $((t_setup - t_start)) ms, VM boot+run+shutdown $((t_end - t_setup)) ms"
exit "$rc"
