#!/usr/bin/env bash
# vcan test stage: run `python -m pytest -m vcan tests/vcan "$@"` where a
# SocketCAN vcan0 exists.
#
#  * Host has SocketCAN (vcan module loadable / `ip link add ... type vcan`
#    works): set up vcan0 (idempotent) and run pytest directly.
#  * Host has no CAN support: install what is missing (apt: qemu-system-x86,
#    linux-image-amd64, can-utils, iproute2, kmod, busybox-static; pip: virtme-ng),
#    boot the newest /boot/vmlinuz-* with virtme-ng (software emulation, the
#    guest sees the host filesystem read-only), create vcan0 inside the guest
#    and run the same pytest command with the same interpreter there.
#
# The script exits with pytest's exit status (5 = no tests collected).
#
# Environment:
#   PYTHON                interpreter that runs the tests (default python3); a
#                         venv's python works, inside the VM too
#   VCAN_STAGE_MODE       auto (default) | host | vm
#   VCAN_BOOT_TIMEOUT     seconds allowed until the guest runs its first
#                         command (default 600)
#   VCAN_STAGE_TIMEOUT    seconds allowed for the whole VM run (default 3600)
#   VCAN_VM_MEMORY        guest memory (default 2G)
#   VCAN_VM_CPUS          guest vCPUs (default: host CPU count, at most 4)
#   VCAN_KERNEL           kernel image to boot (default newest /boot/vmlinuz-*)
#   VCAN_EXTRA_RWDIRS     space-separated extra host folders to make writable
#   VCAN_SKIP_INSTALL=1   never apt-get/pip install anything
set -euo pipefail

log() { printf '[vcan-stage] %s\n' "$*" >&2; }
die() { printf '[vcan-stage] ERROR: %s\n' "$*" >&2; exit 2; }
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }

STAGE_START=$(now)
SCRIPT_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO_ROOT=$(cd "$SCRIPT_DIR/../.." && pwd)
MODE=${VCAN_STAGE_MODE:-auto}
BOOT_TIMEOUT=${VCAN_BOOT_TIMEOUT:-600}
STAGE_TIMEOUT=${VCAN_STAGE_TIMEOUT:-3600}
VM_MEMORY=${VCAN_VM_MEMORY:-2G}
host_cpus=$(nproc 2>/dev/null || echo 1)
VM_CPUS=${VCAN_VM_CPUS:-$((host_cpus > 4 ? 4 : host_cpus))}
export DEBIAN_FRONTEND=noninteractive

case "$MODE" in auto|host|vm) ;; *) die "VCAN_STAGE_MODE must be auto, host or vm (got '$MODE')";; esac

SUDO=()
if [[ $EUID -ne 0 ]]; then
    command -v sudo >/dev/null 2>&1 || die "needs root (or sudo) for apt-get, ip link and qemu"
    SUDO=(sudo -n)
fi

# ---------------------------------------------------------------- installs --
INSTALL_SECONDS=0
APT_UPDATED=0
apt_ensure() {  # apt_ensure PKG... : install the packages that are missing
    local missing=() p t0
    for p in "$@"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
    done
    [[ ${#missing[@]} -eq 0 ]] && return 0
    [[ ${VCAN_SKIP_INSTALL:-0} == 1 ]] && die "missing packages (VCAN_SKIP_INSTALL=1): ${missing[*]}"
    command -v apt-get >/dev/null 2>&1 || die "missing packages and no apt-get: ${missing[*]}"
    t0=$(now)
    if [[ $APT_UPDATED == 0 ]]; then
        log "apt-get update"
        "${SUDO[@]}" apt-get update -q >/dev/null || die "apt-get update failed"
        APT_UPDATED=1
    fi
    log "apt-get install ${missing[*]}"
    "${SUDO[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null \
        || die "apt-get install ${missing[*]} failed"
    INSTALL_SECONDS=$(awk -v s="$INSTALL_SECONDS" -v d="$(elapsed "$t0" "$(now)")" 'BEGIN { print s + d }')
}

pip_ensure() {  # pip_ensure MODULE REQUIREMENT : pip install REQUIREMENT if MODULE can't be imported
    "$PY" -c "import $1" >/dev/null 2>&1 && return 0
    [[ ${VCAN_SKIP_INSTALL:-0} == 1 ]] && die "python module $1 missing (VCAN_SKIP_INSTALL=1)"
    local t0; t0=$(now)
    log "$PY -m pip install $2"
    "$PY" -m pip install -q --disable-pip-version-check --root-user-action=ignore "$2" || die "pip install $2 failed"
    INSTALL_SECONDS=$(awk -v s="$INSTALL_SECONDS" -v d="$(elapsed "$t0" "$(now)")" 'BEGIN { print s + d }')
}

# Resolve the interpreter once. sys.executable keeps a venv's bin/python (not
# its symlink target) and turns a pyenv shim into the real interpreter.
PYTHON_CMD=${PYTHON:-python3}
command -v "$PYTHON_CMD" >/dev/null 2>&1 || die "python interpreter '$PYTHON_CMD' not found"
PY=$("$PYTHON_CMD" -c 'import sys; print(sys.executable)') || die "cannot run $PYTHON_CMD"
[[ -x $PY ]] || die "interpreter path '$PY' is not executable"
log "python: $PY ($("$PY" -c 'import sys; print(sys.version.split()[0])'))"

# Tools the tests use in both modes: ip, modprobe, candump/cansend.
apt_ensure iproute2 kmod can-utils
pip_ensure pytest pytest
pip_ensure can 'python-can>=4.4'

PYTEST_ARGS=(-m vcan tests/vcan "$@")

# ------------------------------------------------------------ host SocketCAN --
can_bind_vcan0() {
    "$PY" - <<'EOF' >/dev/null 2>&1
import socket
s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
s.bind(("vcan0",))
s.close()
EOF
}

setup_host_vcan0() {
    if ! ip link show vcan0 >/dev/null 2>&1; then
        if command -v modprobe >/dev/null 2>&1; then
            "${SUDO[@]}" modprobe vcan >/dev/null 2>&1 || true
        fi
        "${SUDO[@]}" ip link add dev vcan0 type vcan >/dev/null 2>&1 || return 1
    fi
    # CAN FD frames (moteus) need mtu 72; classic frames still pass. A vcan's mtu changes
    # only while it is down.
    if [[ $(cat /sys/class/net/vcan0/mtu 2>/dev/null) != 72 ]]; then
        "${SUDO[@]}" ip link set down vcan0 >/dev/null 2>&1 || true
        "${SUDO[@]}" ip link set vcan0 mtu 72 >/dev/null 2>&1 || log "vcan0: cannot set mtu 72 (CAN FD tests will fail)"
    fi
    "${SUDO[@]}" ip link set up vcan0 >/dev/null 2>&1 || return 1
    can_bind_vcan0
}

if [[ $MODE != vm ]]; then
    if setup_host_vcan0; then
        log "host has SocketCAN: vcan0 is up, running pytest on the host"
        cd "$REPO_ROOT"
        set +e
        "$PY" -m pytest "${PYTEST_ARGS[@]}"
        rc=$?
        set -e
        log "pytest exit status $rc; stage took $(elapsed "$STAGE_START" "$(now)") s (installs ${INSTALL_SECONDS} s)"
        exit "$rc"
    fi
    [[ $MODE == host ]] && die "VCAN_STAGE_MODE=host but vcan0 cannot be set up on this host"
    log "host kernel $(uname -r) has no SocketCAN vcan: running the stage in a QEMU VM"
fi

# ------------------------------------------------------------------- VM mode --
apt_ensure qemu-system-x86 linux-image-amd64 busybox-static
pip_ensure virtme_ng virtme-ng
# vng runs its helpers (virtme-run, ...) through PATH: put the scripts folder
# of $PY's environment (a venv's bin/, pyenv's versions/X/bin) first.
PY_SCRIPTS=$("$PY" -c 'import sysconfig; print(sysconfig.get_path("scripts"))')
export PATH="$PY_SCRIPTS:$PATH"
VNG=$PY_SCRIPTS/vng
[[ -x $VNG ]] || die "virtme-ng is installed for $PY but $VNG was not found"
command -v virtme-run >/dev/null 2>&1 || die "virtme-run (part of virtme-ng) not found in $PY_SCRIPTS"

if [[ -n ${VCAN_KERNEL:-} ]]; then
    KERNEL=$VCAN_KERNEL
else
    KERNEL=$(printf '%s\n' /boot/vmlinuz-* | grep -v '\*$' | sort -V | tail -n 1 || true)
fi
[[ -n $KERNEL && -r $KERNEL ]] || die "no readable kernel image in /boot (linux-image-amd64 installed?)"
KVER=${KERNEL##*/vmlinuz-}
[[ -d /lib/modules/$KVER ]] || die "kernel $KVER has no /lib/modules/$KVER (needed for the vcan module)"
log "installs took ${INSTALL_SECONDS} s"

# Host folders the guest may write to: the repo's logs/ and a per-run folder
# (exit status, boot marker; its tmp/ gets a guest tmpfs for TMPDIR and
# pytest's basetemp, because files on the 9p share break tempfile.TemporaryFile,
# which pytest's output capture uses).
mkdir -p "$REPO_ROOT/logs"
RUN_DIR=$(mktemp -d "${TMPDIR:-/tmp}/vcan-stage.XXXXXX")
VNG_PID=
# shellcheck disable=SC2317  # called by the EXIT trap
cleanup() {
    if [[ -n $VNG_PID ]] && kill -0 "$VNG_PID" 2>/dev/null; then
        log "stopping the VM"
        kill -TERM "$VNG_PID" 2>/dev/null || true  # timeout passes it to vng and qemu
        wait "$VNG_PID" 2>/dev/null || true
    fi
    if [[ -n ${CAT_PID:-} ]]; then wait "$CAT_PID" 2>/dev/null || true; fi
    rm -rf "$RUN_DIR"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
mkdir -p "$RUN_DIR/tmp"
RWDIRS=("$REPO_ROOT/logs" "$RUN_DIR")
for d in ${VCAN_EXTRA_RWDIRS:-}; do mkdir -p "$d"; RWDIRS+=("$d"); done

# The guest script: every value is baked in with printf %q, nothing relies on
# the environment vng passes through.
{
    echo 'set -u'
    printf 'RUN_DIR=%q\nREPO_ROOT=%q\nPY=%q\n' "$RUN_DIR" "$REPO_ROOT" "$PY"
    printf 'PYTEST_ARGS=('; printf ' %q' "${PYTEST_ARGS[@]}"; printf ' )\n'
    cat <<'EOF'
touch "$RUN_DIR/booted"
export PATH="/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin:$PATH"
TMP="$RUN_DIR/tmp"
if ! mount -t tmpfs -o mode=1777 vcan-stage-tmp "$TMP"; then
    TMP=/dev/shm/vcan-stage-tmp; mkdir -p "$TMP"
fi
# The guest's / (and so ~root) is read-only: send caches to the tmpfs too.
mkdir -p "$TMP/cache" "$TMP/mpl"
export TMPDIR="$TMP" XDG_CACHE_HOME="$TMP/cache" MPLCONFIGDIR="$TMP/mpl"
export PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 VCAN_STAGE_IN_VM=1
echo "[vcan-guest] kernel $(uname -r), $(nproc) vCPU(s), up $(cut -d' ' -f1 /proc/uptime) s"
if ! ip link show vcan0 >/dev/null 2>&1; then
    modprobe vcan 2>/dev/null || true
    if ! ip link add dev vcan0 type vcan; then
        echo "[vcan-guest] ERROR: cannot create vcan0" >&2
        echo 3 > "$RUN_DIR/status"; exit 3
    fi
fi
if ! ip link set vcan0 mtu 72; then  # CAN FD (moteus); classic frames still pass
    echo "[vcan-guest] WARNING: cannot set vcan0's mtu to 72: CAN FD tests will fail" >&2
fi
if ! ip link set up vcan0; then
    echo "[vcan-guest] ERROR: cannot bring vcan0 up" >&2
    echo 3 > "$RUN_DIR/status"; exit 3
fi
cd "$REPO_ROOT" || { echo 3 > "$RUN_DIR/status"; exit 3; }
t0=$(cut -d' ' -f1 /proc/uptime)
"$PY" -m pytest -p no:cacheprovider --basetemp="$TMP/pytest" "${PYTEST_ARGS[@]}"
rc=$?
t1=$(cut -d' ' -f1 /proc/uptime)
echo "[vcan-guest] pytest (python start to exit) took $(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }') s"
echo "$rc" > "$RUN_DIR/status"
exit "$rc"
EOF
} > "$RUN_DIR/guest.sh"

# --force-9p: Debian 12 has no Rust virtiofsd; vng would try qemu's old C one
# (it answers --version as root), wait ~3 s for it to fail, then use 9p anyway.
VNG_ARGS=(-r "$KERNEL" --user root --disable-kvm --force-9p --memory "$VM_MEMORY" --cpus "$VM_CPUS" --cwd "$REPO_ROOT")
for d in "${RWDIRS[@]}"; do VNG_ARGS+=(--rwdir "$d"); done
VNG_ARGS+=(--exec "bash $RUN_DIR/guest.sh")
log "booting $KERNEL (no KVM, $VM_CPUS vCPU, $VM_MEMORY; boot timeout ${BOOT_TIMEOUT}s, stage timeout ${STAGE_TIMEOUT}s)"
log "vng ${VNG_ARGS[*]}"

BOOT_START=$(now)
# vng gets no stdin (CI has none). Its output goes through a FIFO: qemu
# reopens /proc/self/fd/1 and 2, which truncates (and then overwrites) a
# regular file that stdout/stderr were redirected to.
mkfifo "$RUN_DIR/console"
cat "$RUN_DIR/console" &
CAT_PID=$!
timeout --kill-after=30 "$STAGE_TIMEOUT" "$VNG" "${VNG_ARGS[@]}" </dev/null >"$RUN_DIR/console" 2>&1 &
VNG_PID=$!
booted=0
while kill -0 "$VNG_PID" 2>/dev/null; do
    if [[ -e $RUN_DIR/booted ]]; then booted=1; break; fi
    if awk -v a="$BOOT_START" -v b="$(now)" -v t="$BOOT_TIMEOUT" 'BEGIN { exit !(b - a > t) }'; then
        kill -TERM "$VNG_PID" 2>/dev/null || true
        wait "$VNG_PID" 2>/dev/null || true
        die "VM did not boot within ${BOOT_TIMEOUT}s (set VCAN_BOOT_TIMEOUT to allow more)"
    fi
    sleep 0.2
done
[[ $booted == 0 && -e $RUN_DIR/booted ]] && booted=1
# Measured on the host clock (the guest's clock comes from the emulated RTC).
[[ $booted == 1 ]] && log "VM booted in $(elapsed "$BOOT_START" "$(now)") s (until the guest ran its first command)"
set +e
wait "$VNG_PID"
vng_rc=$?
VNG_PID=
wait "$CAT_PID"
set -e

if [[ $booted == 0 ]]; then
    die "VM failed to boot (vng exit status $vng_rc, no guest command ran); rerun with 'vng --verbose' to see the kernel log"
fi
if [[ ! -s $RUN_DIR/status ]]; then
    [[ $vng_rc == 124 || $vng_rc == 137 ]] && die "VM stage exceeded VCAN_STAGE_TIMEOUT=${STAGE_TIMEOUT}s"
    die "guest ended without a pytest exit status (vng exit status $vng_rc: guest crash or kernel panic?)"
fi
rc=$(tr -dc '0-9' < "$RUN_DIR/status")
[[ -n $rc ]] || die "unreadable exit status in $RUN_DIR/status"
if [[ $vng_rc != "$rc" ]]; then
    log "note: vng exited $vng_rc but pytest in the guest exited $rc; using pytest's"
fi
log "pytest exit status $rc; VM run took $(elapsed "$BOOT_START" "$(now)") s; stage took $(elapsed "$STAGE_START" "$(now)") s (installs ${INSTALL_SECONDS} s)"
exit "$rc"
