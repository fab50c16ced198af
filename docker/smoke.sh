#!/usr/bin/env bash
# Builds the mambatalk-server image from docker/Dockerfile with podman (no Docker daemon, no
# image registry) and tests the running container. Debian 12, as root, from anywhere:
#
#   docker/smoke.sh
#
# 1. installs podman, runc, debootstrap, curl, binutils, python3-websockets if missing;
# 2. writes a private containers.conf (CONTAINERS_CONF; the system config is not touched);
# 3. makes docker.io/library/debian:bookworm-slim with debootstrap + podman import if absent;
# 4. builds the image with --target prebuilt from a stripped copy of
#    target/release/mambatalk-server (built with cargo if missing), so no Rust image is
#    needed; it and the default two-stage target share the runtime-base stage;
# 5. runs it and checks: GET /ready 200, the image's HEALTHCHECK command, the server runs as
#    uid 10001, one websocket session of the load client (tests/src/bin/load.rs), POST
#    /v1/generate with a WAV, SIGTERM mid-session drains the session and exits 0, image size.
#
# Prints PASS/FAIL per check and exits 1 if any failed. Results: docs/DEPLOY.md.
#
# Environment (all optional):
#   SMOKE_WORK      work folder (default /var/tmp/mambatalk-smoke): containers.conf, build
#                   context, outputs; the debootstrap rootfs is removed once imported
#   SMOKE_IMAGE     tag to build (default localhost/mambatalk-server:smoke)
#   SMOKE_NETWORK   host (default: --network host, MAMBATALK_BIND=127.0.0.1:<free port>) or
#                   bridge (-p 127.0.0.1:<free port>:8080, the image's own bind address)
#   SMOKE_MAX_IMAGE_MB  image size limit of the size check (default 200)
#   SERVER_BIN      server binary to put in the image (default target/release/mambatalk-server)
#   LOAD_BIN        load client (default target/release/load)
#   DEBIAN_MIRROR   for debootstrap (default http://deb.debian.org/debian)
#   SMOKE_REBUILD_BASE=1  remake the base image even if it exists
set -euo pipefail

root=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")/.." && pwd)
work=${SMOKE_WORK:-/var/tmp/mambatalk-smoke}
image=${SMOKE_IMAGE:-localhost/mambatalk-server:smoke}
base=docker.io/library/debian:bookworm-slim
network=${SMOKE_NETWORK:-host}
max_image_mb=${SMOKE_MAX_IMAGE_MB:-200}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
server_bin=${SERVER_BIN:-$root/target/release/mambatalk-server}
load_bin=${LOAD_BIN:-$root/target/release/load}
wav=$root/tests/data/beat2/2_scott_0_1_1.wav
py=/usr/bin/python3
ctr=mambatalk-smoke-$$
t_start=$SECONDS
failures=0
drain_pid=

log() { printf '== %s (%d s)\n' "$*" $((SECONDS - t_start)); }
pass() { printf 'PASS  %s\n' "$*"; }
fail() {
    printf 'FAIL  %s\n' "$*"
    failures=$((failures + 1))
}
die() {
    fail "$*"
    exit 1
}

cleanup() {
    if [[ -n $drain_pid ]]; then kill "$drain_pid" 2>/dev/null || true; fi
    podman rm -f -t 0 "$ctr" >/dev/null 2>&1 || true
    rm -rf "$work/context" "$work/rootfs"
}
trap cleanup EXIT

[[ $(id -u) == 0 ]] || die "run as root (podman with the system storage, apt-get, debootstrap)"
[[ $network == host || $network == bridge ]] || die "SMOKE_NETWORK must be host or bridge"

install_packages() {
    local missing=() p
    for p in podman runc debootstrap curl binutils python3 python3-websockets; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' ||
            missing+=("$p")
    done
    if ((${#missing[@]})); then
        log "installing ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    fi
}

# A private podman configuration: no default ulimits (the container runtime here refuses to
# raise them), cgroupfs instead of systemd, runc, events to a file instead of journald.
write_containers_conf() {
    mkdir -p "$work"
    cat >"$work/containers.conf" <<'EOF'
[containers]
default_ulimits = []

[engine]
cgroup_manager = "cgroupfs"
runtime = "runc"
events_logger = "file"
EOF
    export CONTAINERS_CONF=$work/containers.conf
}

# debian:bookworm-slim, made locally the way the official image is: debootstrap minbase,
# the same dpkg path excludes and apt settings, no docs, man pages, locales or apt lists.
make_base_image() {
    local r=$work/rootfs
    log "making $base with debootstrap from $mirror"
    rm -rf "$r"
    debootstrap --variant=minbase bookworm "$r" "$mirror" >"$work/debootstrap.log" 2>&1 ||
        die "debootstrap (log: $work/debootstrap.log)"
    cat >"$r/etc/dpkg/dpkg.cfg.d/docker" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
path-exclude /usr/share/lintian/*
path-exclude /usr/share/linda/*
EOF
    cat >"$r/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
    echo 'Acquire::Languages "none";' >"$r/etc/apt/apt.conf.d/docker-no-languages"
    echo 'APT::AutoRemove::SuggestsImportant "false";' \
        >"$r/etc/apt/apt.conf.d/docker-autoremove-suggests"
    rm -f "$r/etc/apt/sources.list"
    cat >"$r/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $mirror
Suites: bookworm bookworm-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: ${mirror%/debian}/debian-security
Suites: bookworm-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    find "$r/usr/share/doc" -mindepth 1 -not -type d -not -name copyright -delete
    find "$r/usr/share/doc" -mindepth 1 -type d -empty -delete
    find "$r/usr/share/locale" -mindepth 1 -maxdepth 1 -not -name locale.alias -exec rm -rf {} +
    rm -rf "$r"/usr/share/{man,info,lintian,groff}/* "$r"/var/cache/apt/* \
        "$r"/var/lib/apt/lists/* "$r"/var/log/apt/* "$r"/tmp/*
    find "$r/var/log" -name '*.log' -delete
    tar -C "$r" --numeric-owner -c . |
        podman import --change 'CMD ["bash"]' - "$base" >/dev/null 2>>"$work/debootstrap.log" ||
        die "podman import of the base image"
    rm -rf "$r"
}

ensure_binaries() {
    if [[ ! -x $server_bin || ! -x $load_bin ]] && ! command -v cargo >/dev/null; then
        die "no $server_bin or $load_bin, and no cargo to build them (rustup.rs, or set SERVER_BIN and LOAD_BIN)"
    fi
    if [[ ! -x $server_bin ]]; then
        log "building the server (cargo build --release -p mambatalk-server)"
        (cd "$root" && cargo build --release -p mambatalk-server)
    fi
    if [[ ! -x $load_bin ]]; then
        log "building the load client (cargo build --release -p mambatalk-tests --bin load)"
        (cd "$root" && cargo build --release -p mambatalk-tests --bin load)
    fi
}

# The build context of the prebuilt path: what the runtime stage copies, nothing else.
build_image() {
    local ctx=$work/context t0=$SECONDS
    rm -rf "$ctx"
    mkdir -p "$ctx/docker/prebuilt"
    cp -r "$root/web_client" "$ctx/web_client"
    strip -o "$ctx/docker/prebuilt/mambatalk-server" "$server_bin"
    log "building $image"
    if podman build --format docker --pull=never --network host --target prebuilt \
        -f "$root/docker/Dockerfile" -t "$image" "$ctx" >"$work/build.log" 2>&1; then
        pass "image builds ($((SECONDS - t0)) s)"
    else
        tail -20 "$work/build.log"
        die "image build (log: $work/build.log)"
    fi
    rm -rf "$ctx"
}

free_port() {
    "$py" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

http_code() { curl -s -o /dev/null -w '%{http_code}' -m 10 "$@" || true; }

start_container() {
    port=$(free_port)
    local net_args
    case $network in
    host) net_args=(--network host -e "MAMBATALK_BIND=127.0.0.1:$port") ;;
    bridge) net_args=(-p "127.0.0.1:$port:8080") ;;
    esac
    log "starting $ctr ($network network, port $port)"
    # No healthcheck timer (podman schedules it with systemd, absent here); the check below
    # runs it on demand.
    # podman 4.3 logs errors about the missing systemd: to run.log.
    podman run -d --name "$ctr" --health-interval disable "${net_args[@]}" "$image" \
        >/dev/null 2>>"$work/run.log" || die "podman run (log: $work/run.log)"
    local t0=$SECONDS
    until [[ $(http_code "http://127.0.0.1:$port/ready") == 200 ]]; do
        if ((SECONDS - t0 > 60)) || [[ $(podman inspect -f '{{.State.Running}}' "$ctr") != true ]]; then
            podman logs "$ctr" 2>&1 | tail -20
            die "container did not become ready within 60 s"
        fi
        sleep 0.2
    done
    ready_s=$((SECONDS - t0))
    pid=$(podman inspect -f '{{.State.Pid}}' "$ctr")
}

check_ready() {
    local code
    code=$(http_code "http://127.0.0.1:$port/ready")
    if [[ $code == 200 ]]; then pass "GET /ready 200 (${ready_s} s after podman run)"; else fail "GET /ready: HTTP $code"; fi
}

# The image's HEALTHCHECK: run by podman itself on the bridge network; on the host network
# the server listens on another port than the image's 8080, so the same curl command runs in
# the container with that port.
check_healthcheck() {
    local hc
    hc=$(podman image inspect -f '{{json .Config.Healthcheck.Test}}' "$image")
    if [[ $network == bridge ]]; then
        if podman healthcheck run "$ctr" >/dev/null 2>&1; then
            pass "HEALTHCHECK $hc: healthy"
        else fail "HEALTHCHECK $hc: unhealthy"; fi
    elif podman exec "$ctr" curl -fsS "http://127.0.0.1:$port/ready" >/dev/null; then
        pass "HEALTHCHECK $hc (port $port, in the container): ok"
    else fail "HEALTHCHECK $hc (port $port, in the container)"; fi
}

# The web client in the image: the page and every file of web_client/vendor.txt (the only
# part of node_modules/ the image carries) are served.
check_web() {
    local f n=0 missing=()
    [[ $(http_code "http://127.0.0.1:$port/") == 200 ]] || missing+=("/")
    while read -r f; do
        [[ -z $f || $f == \#* ]] && continue
        n=$((n + 1))
        [[ $(http_code "http://127.0.0.1:$port/$f") == 200 ]] || missing+=("$f")
    done <"$root/web_client/vendor.txt"
    if ((${#missing[@]} == 0)); then
        pass "web client: the page and the $n node_modules files it loads are served"
    else fail "web client: not served: ${missing[*]}"; fi
}

check_user() {
    local uid_exec host_uid user comm
    uid_exec=$(podman exec "$ctr" id -u)
    user=$(podman inspect -f '{{.Config.User}}' "$ctr")
    host_uid=$(awk '/^Uid:/ {print $2}' "/proc/$pid/status")
    comm=$(cat "/proc/$pid/comm")
    if [[ $uid_exec == 10001 && $host_uid == 10001 && $comm == mambatalk-serve* ]]; then
        pass "non-root: User $user, podman exec id -u $uid_exec, PID 1 ($comm, host pid $pid) uid $host_uid"
    else
        fail "non-root: User $user, exec uid $uid_exec, PID 1 $comm uid $host_uid"
    fi
}

check_websocket() {
    local out
    out=$("$load_bin" --url "ws://127.0.0.1:$port/v1/stream" --sessions 1 --seconds 10 \
        --realtime --wav "$wav" --server-pid "$pid" 2>&1) || true
    printf '      %s\n' "$out"
    if grep -q '^sessions 1 sustained 1 .* lost 0 ' <<<"$out"; then
        pass "websocket session (load client, 10 s of audio at real time): sustained, 0 frames lost"
    else fail "websocket session (load client)"; fi
}

check_generate() {
    local code t0=$SECONDS
    code=$(curl -sS -o "$work/generate.json" -w '%{http_code}' -m 300 \
        -H 'Content-Type: audio/wav' --data-binary "@$wav" \
        "http://127.0.0.1:$port/v1/generate") || true
    if [[ $code != 200 ]]; then
        fail "POST /v1/generate: HTTP $code"
        return
    fi
    local summary
    if summary=$("$py" - "$work/generate.json" <<'EOF'
import json, math, sys
r = json.load(open(sys.argv[1]))
b = r["batch"]
n = r["total_frames"]
assert n > 0 and b["type"] == "frames" and b["first"] == 0 and b["count"] == n, "frame count"
assert len(b["frames"]) == n and len(b["time_codes"]) == n, "frames / time codes"
assert n == (r["total_samples"] * 30 + r["sample_rate"] - 1) // r["sample_rate"], "end-of-stream rule"
assert all(math.isfinite(v) for f in b["frames"] for g in f.values() for v in
           (g if isinstance(g[0], float) else [x for xs in g for x in xs])), "finite values"
print(f'{n} frames for {r["duration_seconds"]:.1f} s, model {r["model"]}, trained {r["trained"]}, '
      f'groups {sorted(b["frames"][0])}')
EOF
    ); then
        pass "POST /v1/generate (a $(du -h "$wav" | cut -f1) WAV): 200, $summary ($((SECONDS - t0)) s)"
    else fail "POST /v1/generate: invalid result"; fi
}

# SIGTERM while a session streams: the session gets every frame and done, the process exits 0.
check_sigterm() {
    local marker=$work/drain.marker code t0
    rm -f "$marker"
    "$py" "$root/docker/smoke_drain.py" "ws://127.0.0.1:$port/v1/stream" "$wav" "$marker" 3 \
        >"$work/drain.log" 2>&1 &
    drain_pid=$!
    t0=$SECONDS
    while [[ ! -e $marker ]] && ((SECONDS - t0 < 30)) && kill -0 "$drain_pid" 2>/dev/null; do
        sleep 0.1
    done
    t0=$SECONDS
    podman stop -t 30 "$ctr" >/dev/null 2>>"$work/run.log" || true
    local stop_s=$((SECONDS - t0)) drain_rc=0
    wait "$drain_pid" || drain_rc=$?
    drain_pid=
    sed 's/^/      /' "$work/drain.log"
    code=$(podman inspect -f '{{.State.ExitCode}}' "$ctr")
    if [[ $drain_rc == 0 ]]; then
        pass "SIGTERM mid-session: the session got every frame and done, then shutting_down, close 1001"
    else fail "SIGTERM mid-session: drain (see above)"; fi
    if [[ $code == 0 ]]; then
        pass "SIGTERM (podman stop): container exited with 0 after ${stop_s} s"
    else fail "SIGTERM (podman stop): exit code $code after ${stop_s} s"; fi
    podman logs "$ctr" >"$work/container.log" 2>&1 || true
}

check_size() {
    local bytes mb
    bytes=$(podman image inspect -f '{{.Size}}' "$image")
    mb=$((bytes / 1000000))
    local base_mb
    base_mb=$(($(podman image inspect -f "{{.Size}}" "$base") / 1000000))
    if ((mb <= max_image_mb)); then
        pass "image size $mb MB (base $base_mb MB, limit $max_image_mb MB)"
    else fail "image size $mb MB > $max_image_mb MB"; fi
}

install_packages
write_containers_conf
if [[ ${SMOKE_REBUILD_BASE:-0} == 1 ]] || ! podman image exists "$base"; then
    make_base_image
fi
ensure_binaries
build_image
check_size
start_container
check_ready
check_healthcheck
check_web
check_user
check_websocket
check_generate
check_sigterm
podman rm -f "$ctr" >/dev/null 2>>"$work/run.log"

log "done"
if ((failures)); then
    echo "FAIL: $failures check(s) failed"
    exit 1
fi
echo "PASS: all checks"
