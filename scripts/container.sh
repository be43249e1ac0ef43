#!/usr/bin/env bash
# Builds kerb's container image from the repository's Dockerfile on a machine with no Docker
# engine and no image registry (the development and CI machines): podman with runc as root,
# base images made from Debian's packages, the builder stage offline.
#
#   scripts/container.sh setup            podman, runc and debootstrap installed if missing, configured
#   scripts/container.sh base [--rust]    the base images the Dockerfile names (debian:bookworm-slim;
#                                         with --rust also rust:1.95-slim-bookworm), made if missing
#   scripts/container.sh build [--binary PATH] [--tag TAG]
#                                         the image (default tag kerb:latest). With --binary, the
#                                         runtime stage takes that kerb (CI: the one .ci/run built)
#                                         instead of compiling it again; without, the builder stage
#                                         compiles from source, offline, from this machine's cargo
#                                         registry
#   scripts/container.sh all [--binary PATH]  setup, base, build
#   scripts/container.sh moto             an image of moto's S3 server (for the fleet test)
#   scripts/container.sh postgres         an image of Debian's PostgreSQL (for compose.podman.yaml)
#   scripts/container.sh prepare          setup, the runtime's base image and moto's image: what
#                                         tests/container.rs needs (.ci/run runs it)
#
# With Docker and a registry none of this is needed: `docker build -t kerb .` means the same
# thing (the builder stage compiles from source). Each step prints how long it took to stderr;
# `build` prints the image's tag on stdout.
set -euo pipefail
cd "$(dirname "$0")/.."

# The toolchain the builder stage's image carries: the one the Dockerfile's FROM line names.
rust_version=1.95
slim=docker.io/library/debian:bookworm-slim
rust=docker.io/library/rust:${rust_version}-slim-bookworm
# Where debootstrap fetches from: the first Debian mirror this machine's apt uses.
mirror() {
  local uri
  uri="$(grep -rhoE '^(URIs:|deb) +https?://[^ ]+/debian/?( |$)' /etc/apt/sources.list /etc/apt/sources.list.d 2>/dev/null \
    | head -n 1 | awk '{print $2}')"
  echo "${uri:-http://deb.debian.org/debian}"
}

say() { echo "container.sh: $*" >&2; }
# Scratch directories, removed when the script exits, however it ends.
scratch=()
trap 'rm -rf "${scratch[@]}"' EXIT
# Sets REPLY (not printed: a command substitution's subshell could not add to the list).
scratch_dir() {
  REPLY="$(mktemp -d "/var/tmp/$1.XXXXXX")"
  scratch+=("$REPLY")
}
timed() {
  local what=$1 start=$SECONDS
  shift
  "$@"
  say "$what took $((SECONDS - start)) s"
}

setup() {
  local missing=()
  for tool in podman runc debootstrap; do
    command -v "$tool" >/dev/null 2>&1 || missing+=("$tool")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    command -v apt-get >/dev/null 2>&1 || { say "FATAL: ${missing[*]} missing and no apt-get"; exit 1; }
    say "installing Debian's podman, runc, debootstrap (missing: ${missing[*]})"
    # No recommends: they pull crun, which refuses this sandbox's hybrid cgroup layout. netavark
    # and aardvark-dns give containers their networks and names; iptables maps ports.
    apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      podman runc debootstrap netavark aardvark-dns catatonit iptables >&2
  fi
  # The sandbox cannot raise rlimits, and podman raises nofile and nproc by default: ask for
  # none. runc, not crun (see above). A drop-in, so the system's containers.conf stays as it is.
  mkdir -p /etc/containers/containers.conf.d
  cat >/etc/containers/containers.conf.d/50-kerb.conf <<'EOF'
# Written by kerb's scripts/container.sh: this sandbox cannot raise rlimits, and crun refuses
# its cgroup layout.
[containers]
default_ulimits = []
[engine]
runtime = "runc"
EOF
  # overlayfs cannot be mounted here; vfs (a full copy per layer) can. storage.conf has no
  # drop-ins: write it only where none is, and refuse to run on one that says otherwise.
  if [ ! -e /etc/containers/storage.conf ]; then
    cat >/etc/containers/storage.conf <<'EOF'
# Written by kerb's scripts/container.sh: overlayfs cannot be mounted in this sandbox.
[storage]
driver = "vfs"
runroot = "/run/containers/storage"
graphroot = "/var/lib/containers/storage"
EOF
  fi
  local driver
  driver="$(podman info --format '{{.Store.GraphDriverName}}')"
  [ "$driver" = vfs ] || say "warning: podman's storage driver is $driver, not vfs"
  # A container that cannot start fails here, with podman's own words, not later in a test.
  podman info --format '{{.Host.OCIRuntime.Name}}' | grep -qx runc \
    || { say "FATAL: podman does not use runc"; exit 1; }
}

# debian:bookworm-slim from Debian's packages: a minbase debootstrap, trimmed the way Docker's
# slim images are (no documentation, manuals or locales, now or from later installs).
make_slim() {
  local work rootfs
  scratch_dir kerb-debootstrap
  work=$REPLY
  rootfs="$work/rootfs"
  say "debootstrap bookworm from $(mirror)"
  debootstrap --variant=minbase bookworm "$rootfs" "$(mirror)" >"$work/log" 2>&1 \
    || { tail -n 20 "$work/log" >&2; say "FATAL: debootstrap failed"; exit 1; }
  # What Docker's debian:slim keeps out of every later apt-get install too.
  cat >"$rootfs/etc/dpkg/dpkg.cfg.d/slim" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/linda/*
EOF
  # And what Docker's image tells apt: keep no downloaded packages, caches or translations.
  cat >"$rootfs/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
Acquire::Languages "none";
Acquire::GzipIndexes "true";
Acquire::CompressionTypes::Order:: "gz";
EOF
  find "$rootfs/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete
  find "$rootfs/usr/share/doc" -mindepth 1 -type d -empty -delete
  rm -rf "$rootfs"/usr/share/{man,groff,info,locale,lintian,linda}/* \
    "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/cache/apt/*.bin \
    "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/log/*.log "$rootfs"/var/log/apt/*
  # The same suites as Docker's image (updates and security too), from the same mirror.
  rm -f "$rootfs/etc/apt/sources.list"
  cat >"$rootfs/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $(mirror)
Suites: bookworm bookworm-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: $(mirror)-security
Suites: bookworm-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
  # The same configuration the Docker image declares: a shell as its command.
  tar -C "$rootfs" --numeric-owner -c . \
    | podman import --change 'CMD ["bash"]' - "$slim" >/dev/null
  rm -rf "$work"
}

# rust:<version>-slim-bookworm: the slim base, the C compiler the official image carries, and
# this machine's Rust toolchain (the one rustup has for that version) without its docs, laid
# out as the official image lays it out (RUSTUP_HOME, CARGO_HOME under /usr/local).
make_rust() {
  local sysroot found version work triple=x86_64-unknown-linux-gnu
  sysroot="$(rustc --print sysroot)"
  found="$("$sysroot/bin/rustc" --version)"
  case "$found" in
    "rustc $rust_version".*) version="$(echo "$found" | awk '{print $2}')" ;;
    *) say "FATAL: the builder image must carry Rust $rust_version; this machine has $found"; exit 1 ;;
  esac
  scratch_dir kerb-rust
  work=$REPLY
  # Hard links: the copy costs no disk until podman copies it into its layer.
  cp -al "$sysroot" "$work/toolchain"
  rm -rf "$work/toolchain/share/doc"
  cat >"$work/Containerfile" <<EOF
FROM $slim
RUN apt-get update \\
 && apt-get install -y --no-install-recommends ca-certificates gcc libc6-dev \\
 && rm -rf /var/lib/apt/lists/*
ENV RUSTUP_HOME=/usr/local/rustup CARGO_HOME=/usr/local/cargo \\
    PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \\
    RUST_VERSION=$version
COPY toolchain /usr/local/rustup/toolchains/$version-$triple
RUN mkdir -p /usr/local/cargo/bin \\
 && ln -s /usr/local/rustup/toolchains/$version-$triple/bin/* /usr/local/cargo/bin/ \\
 && cargo --version && rustc --version
EOF
  podman build --pull=never --tag "$rust" "$work" >&2
  rm -rf "$work"
}

base() {
  local with_rust=${1:-}
  podman image exists "$slim" || timed "the base image $slim" make_slim
  if [ "$with_rust" = --rust ]; then
    podman image exists "$rust" || timed "the builder's base image $rust" make_rust
  fi
}

# An image holding only a kerb built beforehand, at the path the builder stage puts it, named
# by its digest (so an unchanged binary is not imported again); older ones are removed.
binary_image() {
  local binary=$1 work digest tag
  [ -x "$binary" ] || { say "FATAL: $binary is not an executable"; exit 1; }
  scratch_dir kerb-binary
  work=$REPLY
  mkdir -p "$work/usr/local/bin"
  # What the builder stage does to the kerb it compiles (see the Dockerfile).
  objcopy --compress-debug-sections=zlib "$binary" "$work/usr/local/bin/kerb"
  chmod 0755 "$work/usr/local/bin/kerb"
  digest="$(sha256sum "$work/usr/local/bin/kerb" | cut -c1-16)"
  tag="localhost/kerb-binary:$digest"
  if ! podman image exists "$tag"; then
    tar -C "$work" --numeric-owner --owner=0 --group=0 -c usr | podman import - "$tag" >/dev/null
  fi
  rm -rf "$work"
  podman images --format '{{.Repository}}:{{.Tag}}' --filter reference=localhost/kerb-binary \
    | { grep -vxF "$tag" || true; } | xargs -r podman rmi >/dev/null 2>&1 || true
  echo "$tag"
}

# An S3-compatible server in a container, for the fleet test: moto's server, the version
# scripts/moto.sh pins, on Debian's Python. Its wheels are fetched here, by this machine's pip
# (PyPI over TLS fails from inside a container), and installed there with no index.
moto_image() {
  local version work tag
  version="$(sed -n 's/^version=//p' scripts/moto.sh)"
  tag="localhost/kerb-moto:$version"
  base
  if ! podman image exists "$tag"; then
    scratch_dir kerb-moto
    work=$REPLY
    python3 -m pip download --quiet --only-binary=:all: --dest "$work/wheels" "moto[server]==$version" >&2
    cat >"$work/Containerfile" <<EOF
FROM $slim
RUN apt-get update \\
 && apt-get install -y --no-install-recommends python3 python3-venv \\
 && rm -rf /var/lib/apt/lists/*
COPY wheels /wheels
RUN python3 -m venv /opt/moto \\
 && /opt/moto/bin/pip install --quiet --no-index --find-links /wheels "moto[server]==$version" \\
 && rm -rf /wheels
USER nobody
ENTRYPOINT ["/opt/moto/bin/moto_server"]
CMD ["-H", "0.0.0.0", "-p", "5000"]
EOF
    podman build --pull=never --format docker --tag "$tag" "$work" >&2
    rm -rf "$work"
  fi
  echo "$tag"
}

# PostgreSQL in a container, from Debian's package, for deploy/compose.podman.yaml: it takes
# the official image's POSTGRES_USER, POSTGRES_PASSWORD and POSTGRES_DB on its first start,
# keeps its cluster in /var/lib/postgresql/data, and answers pg_isready.
postgres_image() {
  local work tag=localhost/kerb-postgres:15
  base
  if ! podman image exists "$tag"; then
    scratch_dir kerb-postgres
    work=$REPLY
    cat >"$work/entrypoint.sh" <<'EOF'
#!/bin/sh
# First start: a cluster with the official image's variables; then the server, as pid 1.
set -eu
bin=/usr/lib/postgresql/15/bin
data=/var/lib/postgresql/data
user=${POSTGRES_USER:-postgres}
if [ ! -s "$data/PG_VERSION" ]; then
  password=$(mktemp)
  printf '%s' "${POSTGRES_PASSWORD:?POSTGRES_PASSWORD must be set}" >"$password"
  "$bin/initdb" -D "$data" -U "$user" --pwfile="$password" --auth-local=trust \
    --auth-host=scram-sha-256 --encoding=UTF8
  rm -f "$password"
  echo "host all all all scram-sha-256" >>"$data/pg_hba.conf"
  # As the official image: the database POSTGRES_DB (default: the user's name) made too.
  if [ "${POSTGRES_DB:-$user}" != postgres ]; then
    "$bin/pg_ctl" -D "$data" -o "-c listen_addresses=''" -w start
    "$bin/createdb" -U "$user" "${POSTGRES_DB:-$user}"
    "$bin/pg_ctl" -D "$data" -m fast -w stop
  fi
fi
exec "$bin/postgres" -D "$data" -c listen_addresses='*'
EOF
    cat >"$work/Containerfile" <<EOF
FROM $slim
# Debian's package makes a cluster of its own at install time unless told not to.
RUN mkdir -p /etc/postgresql-common \\
 && echo "create_main_cluster = false" >/etc/postgresql-common/createcluster.conf \\
 && apt-get update \\
 && apt-get install -y --no-install-recommends postgresql-15 \\
 && rm -rf /var/lib/apt/lists/* \\
 && mkdir -p /var/lib/postgresql/data /var/run/postgresql \\
 && chown postgres:postgres /var/lib/postgresql/data /var/run/postgresql \\
 && chmod 0700 /var/lib/postgresql/data
COPY entrypoint.sh /usr/local/bin/postgres-entrypoint
USER postgres
VOLUME ["/var/lib/postgresql/data"]
EXPOSE 5432
STOPSIGNAL SIGINT
ENTRYPOINT ["sh", "/usr/local/bin/postgres-entrypoint"]
EOF
    podman build --pull=never --format docker --tag "$tag" "$work" >&2
    rm -rf "$work"
  fi
  echo "$tag"
}

build() {
  local binary="" tag=kerb:latest
  while [ $# -gt 0 ]; do
    case "$1" in
      --binary) binary=$2; shift 2 ;;
      --tag) tag=$2; shift 2 ;;
      *) say "unknown option $1"; exit 2 ;;
    esac
  done
  local args=(--pull=never --format docker --tag "$tag")
  # --format docker: the OCI format has no HEALTHCHECK, and podman would drop the Dockerfile's.
  if [ -n "$binary" ]; then
    base
    # The Dockerfile's KERB_BINARY_FROM names the stage the runtime copies kerb from; this one
    # needs no Rust, so buildah skips the builder stage altogether.
    args+=(--build-arg "KERB_BINARY_FROM=$(binary_image "$binary")")
  else
    base --rust
    # crates.io is out of reach from inside a container here (its TLS chain is this machine's,
    # which containers do not trust): the builder compiles from this machine's registry,
    # offline. Everything Cargo.lock names must be in it (`cargo fetch --locked` first).
    cargo fetch --locked >&2
    args+=(--volume "${CARGO_HOME:-$HOME/.cargo}/registry:/usr/local/cargo/registry"
      --env CARGO_NET_OFFLINE=true)
    # buildah decides which stages are used before it expands FROM ${KERB_BINARY_FROM}: it
    # would skip `builder`, then find no image of that name. Docker's BuildKit needs no help.
    args+=(--skip-unused-stages=false)
  fi
  local start=$SECONDS previous
  previous="$(podman image inspect "$tag" --format '{{.Id}}' 2>/dev/null || true)"
  podman build "${args[@]}" . >&2
  say "built $tag in $((SECONDS - start)) s, $(podman image inspect "$tag" --format '{{.Size}}') bytes"
  # The image this tag named before, now nameless: vfs keeps a full copy of each, so CI would
  # fill the disk run by run. (Refused, and kept, while a container still uses it.)
  if [ -n "$previous" ] && [ "$previous" != "$(podman image inspect "$tag" --format '{{.Id}}')" ]; then
    podman rmi "$previous" >/dev/null 2>&1 || true
  fi
  echo "$tag"
}

case "${1:-}" in
  setup) setup ;;
  base) shift; setup; base "$@" ;;
  build) shift; build "$@" ;;
  all) shift; setup; build "$@" ;;
  moto) moto_image ;;
  postgres) postgres_image ;;
  prepare) setup; base; moto_image >/dev/null ;;
  *) sed -n '2,22p' "$0" >&2; exit 2 ;;
esac
