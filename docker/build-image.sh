#!/usr/bin/env bash
# Build the project's container image, gbp-swarm:latest, on this machine.
#
#   docker/build-image.sh                   # auto: pick a base image (see below)
#   docker/build-image.sh --offline-base    # base from debootstrap, never a registry
#   docker/build-image.sh --base python:3.11-slim   # an official image (needs a registry)
#
# Phases (each timed; each skipped when its output is up to date, so reruns are cheap):
#   base       only without a registry: debootstrap a minimal Debian bookworm root
#              filesystem (python3, python3-venv, iproute2, iptables) from the Debian mirror
#              this machine's apt already uses, and `docker import` it as
#              gbp-swarm-base:bookworm (remade when its package list differs from INCLUDE).
#   wheelhouse the project's wheel and every pinned dependency (constraints.txt), as cp311
#              binary wheels, in docker/.build/wheels.
#   context    a small build context: the wheels, the project's wheel and constraints.txt.
#   image      docker build -f docker/Dockerfile --build-arg BASE=... -t gbp-swarm:latest.
#
# Auto mode uses gbp-swarm-base:bookworm if it exists, else the official base image if it is
# present or can be pulled, else builds gbp-swarm-base:bookworm (--offline-base).
# Any base must have CPython 3.11 (the wheels are cp311).
#
# Environment: PYTHON (host python for pip, default python3), DEBIAN_MIRROR (override the
# mirror read from apt's sources), PULL_TIMEOUT (seconds for the registry probe, default 60),
# EXTRAS (the project's extras in the image, default lm; lm,view adds rerun-sdk for the live
# view of compose runs, about 700 MB more).
set -euo pipefail
EXTRAS=${EXTRAS:-lm}

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
BUILD="$ROOT/docker/.build"
IMAGE=gbp-swarm:latest
LOCAL_BASE=gbp-swarm-base:bookworm
OFFICIAL_BASE=python:3.11-slim
SUITE=bookworm
INCLUDE=python3,python3-venv,python3-pip,iproute2,iptables,ca-certificates
PY=${PYTHON:-python3}
PULL_TIMEOUT=${PULL_TIMEOUT:-60}
BASE_PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin

mode=auto        # auto | offline | given
base=""
rebuild_base=0
no_cache=()

usage() { sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "${BASH_SOURCE[0]}"; cat <<EOF
Options:
  --base IMAGE      build FROM IMAGE (e.g. $OFFICIAL_BASE); no debootstrap
  --offline-base    build FROM $LOCAL_BASE, making it with debootstrap if missing
  --rebuild-base    remake $LOCAL_BASE even if it exists (implies --offline-base)
  --tag NAME        image name (default $IMAGE)
  --no-cache        pass --no-cache to docker build
  -h, --help        this text
EOF
}

while (($#)); do
    case "$1" in
        --base) base=${2:?--base needs an image}; mode=given; shift 2 ;;
        --base=*) base=${1#*=}; mode=given; shift ;;
        --offline-base) mode=offline; shift ;;
        --rebuild-base) mode=offline; rebuild_base=1; shift ;;
        --tag) IMAGE=${2:?--tag needs a name}; shift 2 ;;
        --tag=*) IMAGE=${1#*=}; shift ;;
        --no-cache) no_cache=(--no-cache); shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "unknown option: $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [[ $mode == given && $base == "$LOCAL_BASE" ]]; then mode=offline; fi

log() { printf '[build-image %(%H:%M:%S)T] %s\n' -1 "$*" >&2; }
die() { log "error: $*"; exit 1; }

# ---- timings ------------------------------------------------------------------------------
declare -a SUMMARY=()
now_ms() { echo $(( $(date +%s%N) / 1000000 )); }
T_ALL=$(now_ms)
phase_begin() { PHASE=$1; T0=$(now_ms); log "== phase $PHASE"; }
phase_end() {  # $1: what happened
    local ms=$(( $(now_ms) - T0 ))
    SUMMARY+=("$(printf '%-11s %6d.%01ds  %s' "$PHASE" $((ms / 1000)) $(((ms % 1000) / 100)) "$1")")
    log "== phase $PHASE: $1 ($((ms / 1000)).$(((ms % 1000) / 100))s)"
}
print_summary() {
    local ms=$(( $(now_ms) - T_ALL ))
    echo "phase        time    result"
    printf '%s\n' "${SUMMARY[@]}"
    printf '%-11s %6d.%01ds\n' total $((ms / 1000)) $(((ms % 1000) / 100))
}

image_exists() { docker image inspect "$1" >/dev/null 2>&1; }
sha() { sha256sum | cut -c1-64; }

# ---- preflight ----------------------------------------------------------------------------
command -v docker >/dev/null || die "docker CLI not found"
docker info >/dev/null 2>&1 || die "the Docker Engine does not answer (is the daemon running?)"
mkdir -p "$BUILD"
exec 9>"$BUILD/.lock"
flock -n 9 || die "another build-image.sh is running (lock $BUILD/.lock)"

# ---- choose the base image ----------------------------------------------------------------
if [[ $mode == auto ]]; then
    if image_exists "$LOCAL_BASE"; then
        mode=offline
        log "using existing $LOCAL_BASE"
    elif image_exists "$OFFICIAL_BASE"; then
        mode=given; base=$OFFICIAL_BASE
        log "using local $OFFICIAL_BASE"
    else
        log "probing the registry: docker pull $OFFICIAL_BASE (timeout ${PULL_TIMEOUT}s)"
        if timeout "$PULL_TIMEOUT" docker pull -q "$OFFICIAL_BASE" >/dev/null 2>&1; then
            mode=given; base=$OFFICIAL_BASE
            log "registry reachable: using $OFFICIAL_BASE"
        else
            mode=offline
            log "no registry reachable: building the base with debootstrap"
        fi
    fi
fi
[[ $mode == offline ]] && base=$LOCAL_BASE

# ---- phase base: debootstrap + docker import ----------------------------------------------

# Print "URI SUITE" for every deb source of this machine's apt (deb822 and one-line format).
apt_sources() {
    local f
    for f in /etc/apt/sources.list.d/*.sources; do
        [[ -f $f ]] || continue
        awk '
            function flush() {
                if (types ~ /(^| )deb( |$)/ && enabled != "no")
                    for (i = 1; i <= nu; i++) for (j = 1; j <= ns; j++) print u[i], s[j]
                types = ""; enabled = ""; nu = 0; ns = 0
            }
            /^[ \t]*#/ { next }
            /^[ \t]*$/ { flush(); next }
            /^[ \t]/ {  # continuation of the previous field
                if (key == "uris") { n = split($0, x, /[ \t]+/); for (k = 1; k <= n; k++) if (x[k] != "") u[++nu] = x[k] }
                else if (key == "suites") { n = split($0, x, /[ \t]+/); for (k = 1; k <= n; k++) if (x[k] != "") s[++ns] = x[k] }
                next
            }
            {
                key = tolower($1); sub(/:$/, "", key); $1 = ""; sub(/^[ \t]+/, "")
                if (key == "types") types = $0
                else if (key == "enabled") enabled = tolower($0)
                else if (key == "uris") nu = split($0, u, /[ \t]+/)
                else if (key == "suites") ns = split($0, s, /[ \t]+/)
            }
            END { flush() }' "$f"
    done
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
        [[ -f $f ]] || continue
        sed -e 's/#.*//' -e 's/\[[^]]*\]//g' "$f" | awk '$1 == "deb" && NF >= 3 { print $2, $3 }'
    done
}

# The mirror of the main Debian archive: a deb source whose suite is a release (no -updates,
# -security, -backports) and whose Release file says Origin: Debian.
debian_mirror() {
    if [[ -n ${DEBIAN_MIRROR:-} ]]; then echo "$DEBIAN_MIRROR"; return; fi
    local uri suite first="" seen=" "
    while read -r uri suite; do
        uri=${uri%/}
        [[ $uri =~ ^(https?|ftp|file): ]] || continue
        [[ $suite == *-* || $uri == *security* ]] && continue
        [[ $seen == *" $uri "* ]] && continue
        seen+="$uri "
        [[ -n $first ]] || first=$uri
        # (read the whole file first: grep -q closing the pipe early would fail under pipefail)
        if command -v curl >/dev/null &&
            grep -q '^Origin: Debian' <<<"$(curl -fsL --max-time 20 "$uri/dists/$SUITE/Release" 2>/dev/null)"; then
            echo "$uri"; return
        fi
    done < <(apt_sources)
    if [[ -n $first ]]; then
        log "warning: could not confirm a Debian mirror serving $SUITE; trying $first"
        echo "$first"; return
    fi
    return 1
}

unmount_under() {  # lazily unmount anything left mounted below $1 (a failed debootstrap)
    local m
    while read -r m; do umount -l "$m" 2>/dev/null || true; done < <(
        awk -v p="$1/" 'index($2, p) == 1 { print $2 }' /proc/mounts | sort -r)
}

build_local_base() {
    local rootfs="$BUILD/rootfs-$SUITE" mirror
    if ! command -v debootstrap >/dev/null; then
        command -v apt-get >/dev/null || die "debootstrap is missing and there is no apt-get"
        log "installing debootstrap"
        [[ $(id -u) == 0 ]] || die "installing debootstrap needs root"
        apt-get install -y -q debootstrap debian-archive-keyring >/dev/null 2>&1 ||
            { apt-get update -q >/dev/null && apt-get install -y -q debootstrap debian-archive-keyring >/dev/null; }
    fi
    [[ $(id -u) == 0 ]] || die "debootstrap needs root"
    mirror=$(debian_mirror) || die "no Debian mirror in apt's sources; set DEBIAN_MIRROR=URL"
    log "debootstrap $SUITE from the machine's Debian mirror"
    unmount_under "$rootfs"
    rm -rf --one-file-system "$rootfs"
    debootstrap --variant=minbase --include="$INCLUDE" "$SUITE" "$rootfs" "$mirror" \
        >"$BUILD/debootstrap.log" 2>&1 ||
        { tail -n 30 "$BUILD/debootstrap.log" >&2; unmount_under "$rootfs"; die "debootstrap failed (log: $BUILD/debootstrap.log)"; }
    unmount_under "$rootfs"
    # Shrink: downloaded .debs, package lists, docs the image never reads.
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
        "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
        "$rootfs"/var/log/*.log "$rootfs"/tmp/*
    log "docker import -> $LOCAL_BASE ($(du -sh "$rootfs" | cut -f1) root filesystem)"
    tar --numeric-owner -C "$rootfs" \
        --exclude='./dev/*' --exclude='./proc/*' --exclude='./sys/*' -c . |
        docker import \
            -c "ENV PATH=$BASE_PATH" -c 'ENV LANG=C.UTF-8' -c 'CMD ["/bin/bash"]' \
            -m "$BASE_COMMENT" - "$LOCAL_BASE" >/dev/null
    rm -rf --one-file-system "$rootfs"
    docker run --rm "$LOCAL_BASE" sh -c 'python3 --version && tc -V && iptables --version' >&2 ||
        die "the imported base image does not run python3, tc and iptables"
}

BASE_COMMENT="debootstrap --variant=minbase $SUITE (+$INCLUDE)"
base_is_current() {  # the local base exists and was made from the current package list
    image_exists "$LOCAL_BASE" &&
        [[ $(docker image inspect -f '{{.Comment}}' "$LOCAL_BASE" 2>/dev/null) == "$BASE_COMMENT" ]]
}

phase_begin base
if [[ $mode == offline ]]; then
    if ((rebuild_base)) || ! base_is_current; then
        image_exists "$LOCAL_BASE" && ! ((rebuild_base)) &&
            log "$LOCAL_BASE was made from another package list: remaking it (+$INCLUDE)"
        build_local_base
        phase_end "made $LOCAL_BASE"
    else
        phase_end "cached: $LOCAL_BASE exists"
    fi
else
    phase_end "skipped: using $base"
fi

# ---- phase wheelhouse ---------------------------------------------------------------------
WHEELS="$BUILD/wheels"
PROJ="$BUILD/project-wheel"
SRC="$BUILD/src"
phase_begin wheelhouse
command -v "$PY" >/dev/null || die "no host python '$PY' (set PYTHON=...)"
"$PY" -m pip --version >/dev/null 2>&1 || die "'$PY -m pip' does not work"
read -r py_impl py_ver < <("$PY" -c 'import sys; print(sys.implementation.name, "%d.%d" % sys.version_info[:2])')
arch=$(uname -m)
# The project's packages, from pyproject's [tool.setuptools.packages.find] include patterns.
mapfile -t pkg_dirs < <(cd "$ROOT" && "$PY" - <<'EOF'
import glob, tomllib
conf = tomllib.load(open("pyproject.toml", "rb"))
pats = conf.get("tool", {}).get("setuptools", {}).get("packages", {}).get("find", {}).get("include", [])
dirs = {p.split(".")[0].rstrip("*") for p in pats} or {d.split("/")[0] for d in glob.glob("*/__init__.py")}
print("\n".join(sorted(d for d in dirs if d and glob.os.path.isdir(d))))
EOF
)
# Files that go into the project's wheel: git's view (tracked + untracked, not ignored).
list_sources() {
    local files=(pyproject.toml setup.cfg setup.py MANIFEST.in README.md README.rst LICENSE)
    cd "$ROOT"
    if git rev-parse --is-inside-work-tree >/dev/null 2>&1; then
        git ls-files -co --exclude-standard -- "${files[@]}" "${pkg_dirs[@]}"
    else
        find "${pkg_dirs[@]}" -type f ! -name '*.pyc' ! -path '*/__pycache__/*'
        for f in "${files[@]}"; do [[ -f $f ]] && echo "$f"; done
    fi | sort -u | while read -r f; do [[ -f $f ]] && echo "$f"; done
}
mapfile -t src_files < <(list_sources)
src_stamp=$( (cd "$ROOT" && printf '%s\n' "${src_files[@]}" && cat -- "${src_files[@]}") | sha)
deps_stamp=$( (cat "$ROOT/constraints.txt" "$ROOT/pyproject.toml"; echo "$py_impl $py_ver $arch $EXTRAS") | sha)

if [[ $py_impl == cpython && $py_ver == 3.11 ]]; then
    cross=()
else  # another host python: fetch cp311 manylinux wheels explicitly
    cross=(--python-version 3.11 --implementation cp --abi cp311 --abi abi3 --abi none
        --platform "manylinux2014_$arch")
    for v in $(seq 17 36); do cross+=(--platform "manylinux_2_${v}_$arch"); done
    log "host python is $py_impl $py_ver: downloading cp311 wheels with explicit tags"
fi

did=()
# 1. The project's own wheel, built from a clean copy of its sources (no stale build/ dir).
if [[ $(cat "$PROJ/.stamp" 2>/dev/null) != "$src_stamp" ]] || ! compgen -G "$PROJ/*.whl" >/dev/null; then
    rm -rf "$SRC" "$PROJ"; mkdir -p "$SRC" "$PROJ"
    (cd "$ROOT" && tar -cf - -- "${src_files[@]}") | tar -C "$SRC" -xf -
    # pyproject names a readme; an empty one keeps setuptools happy if it is not written yet.
    grep -q '^readme *= *"README.md"' "$SRC/pyproject.toml" && [[ ! -f $SRC/README.md ]] && : >"$SRC/README.md"
    "$PY" -m pip wheel -q --no-deps --wheel-dir "$PROJ" "$SRC" >&2
    echo "$src_stamp" >"$PROJ/.stamp"
    did+=("project wheel built")
fi
proj_whl=$(compgen -G "$PROJ/*.whl" | head -n 1)
# 2. Every dependency, pinned by constraints.txt, binary wheels only.
if [[ $(cat "$WHEELS/.stamp" 2>/dev/null) != "$deps_stamp" ]]; then
    rm -rf "$WHEELS"; mkdir -p "$WHEELS"
    if ((${#cross[@]})); then
        "$PY" -m pip download -q --only-binary=:all: "${cross[@]}" --dest "$WHEELS" \
            -c "$ROOT/constraints.txt" "${proj_whl}[$EXTRAS]" >&2
    else
        "$PY" -m pip wheel -q --only-binary=:all: --wheel-dir "$WHEELS" \
            -c "$ROOT/constraints.txt" "${proj_whl}[$EXTRAS]" >&2
    fi
    echo "$deps_stamp" >"$WHEELS/.stamp"
    did+=("dependencies fetched")
fi
# The wheelhouse holds the dependencies only; the project's wheel is a layer of its own.
rm -f "$WHEELS"/gbp_swarm-*.whl
n_wheels=$(compgen -G "$WHEELS/*.whl" | wc -l)
what="up to date"
((${#did[@]})) && what=$(IFS=,; echo "${did[*]}")
phase_end "$what: $n_wheels wheels, $(du -sh "$WHEELS" | cut -f1)"

# ---- phase context ------------------------------------------------------------------------
CTX="$BUILD/context"
phase_begin context
rm -rf "$CTX"; mkdir -p "$CTX"
cp -al "$WHEELS" "$CTX/wheels" 2>/dev/null || cp -a "$WHEELS" "$CTX/wheels"
rm -f "$CTX/wheels/.stamp"
mkdir -p "$CTX/project"; cp "$proj_whl" "$CTX/project/"
cp "$ROOT/constraints.txt" "$CTX/constraints.txt"
phase_end "$(du -sh "$CTX" | cut -f1) in $CTX"

# ---- phase image --------------------------------------------------------------------------
phase_begin image
log "docker build --build-arg BASE=$base -t $IMAGE"
labels=(--label gbp-swarm.build=image --label "gbp-swarm.sources=$src_stamp"
    --label "org.opencontainers.image.revision=$(git -C "$ROOT" rev-parse -q --verify HEAD 2>/dev/null || echo unknown)")
# The dependency stage is tagged (gbp-swarm:deps) so that it stays as the build cache and
# superseded stages and images (untagged, labelled gbp-swarm.build) can be pruned safely.
deps_tag="${IMAGE%:*}:deps"
docker build "${no_cache[@]}" -f "$ROOT/docker/Dockerfile" --build-arg BASE="$base" \
    --target deps -t "$deps_tag" "$CTX" >&2
docker build "${no_cache[@]}" -f "$ROOT/docker/Dockerfile" --build-arg BASE="$base" "${labels[@]}" \
    -t "$IMAGE" "$CTX" >&2
docker image prune -f --filter label=gbp-swarm.build >/dev/null || true
size=$(docker image inspect -f '{{.Size}}' "$IMAGE")
phase_end "$IMAGE from $base, $((size / 1000000)) MB"

print_summary
