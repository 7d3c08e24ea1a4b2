#!/usr/bin/env bash
# The aarch64 check: flightstack installed from wheels and run on arm64 Debian 12 (Python 3.11) under qemu user-mode
# emulation, on an x86-64 Debian/Ubuntu host, as root. What it does and what it printed: docs/aarch64.md.
#
#   sudo tools/aarch64_check.sh [ROOT] [OUT]
#
#   ROOT  the arm64 root folder, made with debootstrap if it does not hold one yet (default /tmp/arm64root);
#         keep it outside the repository, it is ~1.5 GB
#   OUT   folder for the logs (default ROOT-check-<date>, next to ROOT)
#
# Environment:
#   MIRROR=URL          Debian mirror for debootstrap (default: debootstrap's own)
#   STAGES="..."        a subset of: host root install bench sim test (default all, in that order)
#   TESTS="..."         test files run in the root (default below)
#   BENCH_STEPS=N       timed NMPC steps per constraint count (default 200)
#   SIM_MISSION=FILE    mission of the one `flightstack sim` and of the benchmark's controller settings (default
#                       missions/two_swap.yaml; the benchmark's own default path exists only in an editable install)
#   REF=REV             git revision of this repository that is installed (default HEAD: committed work only)
#
# Everything CPU-heavy runs under `nice -n 19`, one emulated process at a time.
set -euo pipefail

ROOT=${1:-/tmp/arm64root}
OUT=${2:-${ROOT%/}-check-$(date +%Y%m%d-%H%M%S)}
STAGES=${STAGES:-host root install bench sim test}
TESTS=${TESTS:-tests/config/test_config.py tests/test_frames.py tests/model/test_model.py \
tests/control/test_reference.py tests/test_bounds.py tests/control/test_nmpc.py tests/estimation/test_estimation.py \
tests/comms/test_signing.py tests/comms/test_neighbours.py tests/sim/test_sim.py}
BENCH_STEPS=${BENCH_STEPS:-200}
SIM_MISSION=${SIM_MISSION:-missions/two_swap.yaml}
REF=${REF:-HEAD}
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PROJECT=/opt/flightstack   # inside the root
VENV=/opt/venv             # inside the root
# Packages from the project's extras that have aarch64 wheels (motioncapture has none: tried separately below).
EXTRAS="pytest>=7 hypothesis>=6 ruff>=0.4 dask[distributed]>=2024.1 mavsdk>=2.0"

mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
say() { printf '\n== %s\n' "$*" | tee -a "$OUT/check.log"; }
case "$ROOT" in "$REPO"|"$REPO"/*) echo "ROOT must be outside the repository" >&2; exit 2 ;; esac
[ "$(id -u)" = 0 ] || { echo "run as root (debootstrap, chroot, binfmt_misc)" >&2; exit 2; }

# Run a command in the root with a clean environment (the host's pip settings and caches stay outside).
in_root() {
    nice -n 19 chroot "$ROOT" /usr/bin/env -i HOME=/root PATH="$VENV/bin:/usr/local/bin:/usr/bin:/bin" \
        LANG=C.UTF-8 TERM=dumb MPLBACKEND=Agg OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 "$@"
}

# Run a shell command line in the project folder of the root; its wall time goes to stderr's last line.
timed() {
    in_root /bin/bash -c "cd $PROJECT && TIMEFORMAT='wall %R s (user %U s, sys %S s)' && time $1"
}

mount_root() {
    for fs in proc sys dev; do
        mountpoint -q "$ROOT/$fs" || mount --bind "/$fs" "$ROOT/$fs"
    done
    cp -L /etc/resolv.conf "$ROOT/etc/resolv.conf"
    # Certificate authorities added locally on the host (a proxy's, say) are trusted in the root too.
    if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
        cp /usr/local/share/ca-certificates/*.crt "$ROOT/usr/local/share/ca-certificates/"
        in_root /usr/sbin/update-ca-certificates >/dev/null 2>&1
    fi
}

unmount_root() {
    for fs in dev sys proc; do
        if mountpoint -q "$ROOT/$fs"; then umount -l "$ROOT/$fs"; fi
    done
}

stage_host() {
    say "host: qemu-user-static, binfmt-support, debootstrap"
    if ! command -v debootstrap >/dev/null || ! command -v qemu-aarch64-static >/dev/null; then
        apt-get update
        DEBIAN_FRONTEND=noninteractive apt-get install -y debootstrap qemu-user-static binfmt-support
    fi
    # A container has no binfmt_misc mounted and no init to register the handlers: do both by hand. The F flag
    # (qemu-user-static's default) makes the kernel open the interpreter now, so it also works inside the chroot.
    mountpoint -q /proc/sys/fs/binfmt_misc || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc
    [ -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ] || update-binfmts --enable qemu-aarch64
    grep -E '^(enabled|interpreter|flags)' /proc/sys/fs/binfmt_misc/qemu-aarch64 | tee -a "$OUT/check.log"
    qemu-aarch64-static --version | head -1 | tee -a "$OUT/check.log"
}

stage_root() {
    if [ -e "$ROOT/etc/debian_version" ]; then
        say "root: $ROOT exists (Debian $(cat "$ROOT/etc/debian_version")), kept"
    else
        say "root: debootstrap arm64 bookworm into $ROOT"
        mkdir -p "$ROOT"
        # shellcheck disable=SC2086  # MIRROR is one optional word
        nice -n 19 debootstrap --arch=arm64 --variant=minbase \
            --include=python3,python3-venv,python3-dev,gcc,libc6-dev,git,ca-certificates \
            bookworm "$ROOT" ${MIRROR:-} 2>&1 | tail -3 | tee -a "$OUT/check.log"
    fi
    mount_root
    in_root /usr/bin/python3 -c 'import platform, sys; print(platform.machine(), platform.libc_ver(), sys.version)' \
        | tee -a "$OUT/check.log"
    in_root /usr/bin/gcc --version | head -1 | tee -a "$OUT/check.log"
}

stage_install() {
    mount_root
    say "install: git clone of $REF ($(git -C "$REPO" rev-parse "$REF")) into $PROJECT"
    rm -rf "$ROOT$PROJECT"
    git clone --quiet --no-hardlinks "$REPO" "$ROOT$PROJECT"
    git -C "$ROOT$PROJECT" checkout --quiet "$(git -C "$REPO" rev-parse "$REF")"
    [ -d "$ROOT$VENV" ] || in_root /usr/bin/python3 -m venv "$VENV"
    in_root pip install --upgrade pip 2>&1 | tail -1 | tee -a "$OUT/check.log"
    # Wheels only, except filterpy, which PyPI has as a pure-Python sdist only (it builds without a compiler), and
    # the project itself (a source tree).
    say "install: pip install --only-binary=:all: --no-binary=filterpy $PROJECT $EXTRAS"
    # shellcheck disable=SC2086
    in_root pip install --only-binary=:all: --no-binary=filterpy "$PROJECT" $EXTRAS 2>&1 | tee -a "$OUT/install.log"
    grep -E '^(Building wheel|  Building wheel|Successfully installed)' "$OUT/install.log" | tee -a "$OUT/check.log" \
        || true
    say "install: motioncapture (no aarch64 wheel is expected)"
    if in_root pip install --only-binary=:all: 'motioncapture>=1.1' >"$OUT/motioncapture.log" 2>&1; then
        echo "motioncapture installed" | tee -a "$OUT/check.log"
    else
        grep -E 'ERROR' "$OUT/motioncapture.log" | head -2 | tee -a "$OUT/check.log"
    fi
    in_root pip freeze --exclude-editable | tee "$OUT/pip-freeze.txt" >/dev/null
    say "install: $(wc -l <"$OUT/pip-freeze.txt") packages, list in $OUT/pip-freeze.txt"
}

stage_bench() {
    mount_root
    local cache=/root/.cache/flightstack
    say "bench: the first start builds the controller code on the target (cache $cache emptied first)"
    in_root /bin/rm -rf "$cache"
    timed "flightstack bench nmpc --steps $BENCH_STEPS --mission $SIM_MISSION --json" \
        >"$OUT/bench-first.json" 2>"$OUT/bench-first.err" || true
    tail -1 "$OUT/bench-first.err" | tee -a "$OUT/check.log"
    cat "$OUT/bench-first.json" | tee -a "$OUT/check.log"
    in_root /usr/bin/python3 - <<EOF | tee -a "$OUT/check.log"
import pathlib
libs = sorted(pathlib.Path("$cache").rglob("*.so"))
machines = {183: "aarch64", 62: "x86-64"}
for lib in libs:
    head = lib.read_bytes()[:20]
    print(f"{lib.name}: ELF {machines.get(int.from_bytes(head[18:20], 'little'), 'other')}, {lib.stat().st_size} bytes")
print(f"{len(libs)} compiled controller libraries in $cache")
EOF
    say "bench: the second start loads the cached controller code"
    timed "flightstack bench nmpc --steps $BENCH_STEPS --mission $SIM_MISSION --json" \
        >"$OUT/bench-cached.json" 2>"$OUT/bench-cached.err" || true
    tail -1 "$OUT/bench-cached.err" | tee -a "$OUT/check.log"
    cat "$OUT/bench-cached.json" | tee -a "$OUT/check.log"
}

stage_sim() {
    mount_root
    say "sim: flightstack sim $SIM_MISSION"
    timed "flightstack sim $SIM_MISSION --no-progress --out /tmp/sim-aarch64" 2>&1 | tee "$OUT/sim.log" | tail -40 \
        | tee -a "$OUT/check.log"
}

stage_test() {
    mount_root
    say "test: pytest $TESTS"
    # shellcheck disable=SC2086
    in_root /bin/sh -c "cd $PROJECT && python -m pytest -q -p no:cacheprovider $TESTS" 2>&1 \
        | tee "$OUT/pytest.log" | tail -15 | tee -a "$OUT/check.log"
}

trap unmount_root EXIT
say "aarch64 check of $REPO, root $ROOT, logs $OUT"
for stage in $STAGES; do
    "stage_$stage"
done
say "done: $OUT/check.log"
