#!/usr/bin/env bash
# Builds the cluster's image, `usg:latest` (or --tag), on an engine that reaches no
# container registry: the host's `usg` binary and the shared libraries it links, on an
# empty base (`FROM scratch`), run as a non-root user with /runs as its volume. Nothing is
# pulled. Where the engine does reach a registry, `--multi-stage` builds deploy/Dockerfile
# instead (a Rust build stage and a Debian runtime stage).
#
#   deploy/build.sh                        # builds target/release/usg first if it is missing
#   deploy/build.sh --binary PATH          # another build of usg (it is stripped in the image)
#   deploy/build.sh --multi-stage          # docker build -f deploy/Dockerfile .
set -euo pipefail
cd "$(dirname "$0")/.."

tag="usg:latest"
binary=""
multi=0
while [ $# -gt 0 ]; do
  case "$1" in
    --tag) tag="$2"; shift 2 ;;
    --binary) binary="$2"; shift 2 ;;
    --multi-stage) multi=1; shift ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "deploy/build.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

if [ "$multi" = 1 ]; then
  DOCKER_BUILDKIT=1 exec docker build -f deploy/Dockerfile -t "$tag" .
fi

if [ -z "$binary" ]; then
  binary=target/release/usg
  if [ ! -x "$binary" ]; then
    echo "deploy/build.sh: building $binary (cargo build --release --bin usg)" >&2
    cargo build --release --locked --bin usg
  fi
fi
[ -x "$binary" ] || { echo "deploy/build.sh: $binary is not an executable" >&2; exit 1; }

ctx=$(mktemp -d)
trap 'rm -rf "$ctx"' EXIT
root="$ctx/rootfs"
mkdir -p "$root/usr/local/bin" "$root/etc" "$root/runs" "$root/tmp"
# The mount points of the cluster's certificate volumes (deploy/compose.yaml): a named
# volume starts as a copy of its mount point, so these make them writable by whichever
# user the roles run as (USG_UID), sticky as /tmp is; the keys themselves are 0600.
for f in router learner commander monitor actors; do mkdir -p "$root/certs/$f"; done
chmod 1777 "$root/runs" "$root/tmp" "$root/certs"/*
cp "$binary" "$root/usr/local/bin/usg"
strip "$root/usr/local/bin/usg" 2>/dev/null || true
# The dynamic loader and every library the binary links, at the paths the binary names.
for lib in $(ldd "$binary" | awk '$3 ~ /^\// {print $3} $1 ~ /^\// {print $1}'); do
  mkdir -p "$root$(dirname "$lib")"
  cp -L "$lib" "$root$lib"
done
# The user the roles run as (uid 10001), and a group for it.
printf 'root:x:0:0:root:/:/sbin/nologin\nusg:x:10001:10001:usg:/runs:/sbin/nologin\n' >"$root/etc/passwd"
printf 'root:x:0:\nusg:x:10001:\n' >"$root/etc/group"
cp deploy/Dockerfile.scratch "$ctx/Dockerfile"
# The image's files, owned by root; /runs, /tmp and /certs/* writable by the roles' user.
docker build --no-cache --force-rm -t "$tag" \
  --label "org.opencontainers.image.revision=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)" \
  "$ctx"
docker run --rm "$tag" --version
