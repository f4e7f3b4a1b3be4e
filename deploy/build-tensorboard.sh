#!/usr/bin/env bash
# Builds `usg-tensorboard:latest` (or --tag), the image of the cluster's optional
# TensorBoard service (deploy/compose.yaml, profile `tensorboard`), on an engine that
# reaches no container registry: a Debian base made by `debootstrap` from Debian's
# package mirror, Python's venv with `tensorboard` from PyPI, run as a non-root user.
# Nothing is pulled from a container registry. It needs root (debootstrap and chroot)
# and the `debootstrap` package (`apt-get install debootstrap`).
#
#   sudo deploy/build-tensorboard.sh
#   sudo deploy/build-tensorboard.sh --mirror http://deb.debian.org/debian --suite bookworm
#
# Where pip reaches PyPI through a proxy with its own certificate authority, the host's
# bundle ($PIP_CERT, else $SSL_CERT_FILE, else /etc/ssl/certs/ca-certificates.crt) is
# lent to the build and removed before the image is made.
set -euo pipefail

tag="usg-tensorboard:latest"
mirror="http://deb.debian.org/debian"
suite="bookworm"
version="2.22.0"
while [ $# -gt 0 ]; do
  case "$1" in
    --tag) tag="$2"; shift 2 ;;
    --mirror) mirror="$2"; shift 2 ;;
    --suite) suite="$2"; shift 2 ;;
    --version) version="$2"; shift 2 ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "deploy/build-tensorboard.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ "$(id -u)" = 0 ] || { echo "deploy/build-tensorboard.sh: needs root (debootstrap, chroot)" >&2; exit 1; }
command -v debootstrap >/dev/null \
  || { echo "deploy/build-tensorboard.sh: debootstrap is missing (apt-get install debootstrap)" >&2; exit 1; }

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
root="$work/rootfs"
echo "deploy/build-tensorboard.sh: debootstrap $suite from $mirror (about 2 minutes)" >&2
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  "$suite" "$root" "$mirror" >"$work/debootstrap.log" 2>&1 \
  || { tail -20 "$work/debootstrap.log" >&2; exit 1; }

ca="${PIP_CERT:-${SSL_CERT_FILE:-/etc/ssl/certs/ca-certificates.crt}}"
cp /etc/resolv.conf "$root/etc/resolv.conf"
cert_arg=()
if [ -f "$ca" ]; then
  cp "$ca" "$root/tmp/host-ca.crt"
  cert_arg=(--cert /tmp/host-ca.crt)
fi
# A clean environment: the host's pip and requests settings name host paths.
env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin chroot "$root" /bin/sh -ec "
  python3 -m venv /opt/tensorboard
  /opt/tensorboard/bin/pip install --no-cache-dir -q --disable-pip-version-check \
    ${cert_arg[*]} 'tensorboard==$version'
  groupadd -g 10001 usg
  useradd -u 10001 -g 10001 -d /tmp -s /usr/sbin/nologin usg
"
rm -f "$root/tmp/host-ca.crt" "$root/etc/resolv.conf"
rm -rf "$root/var/cache/apt" "$root/var/lib/apt/lists" "$root/usr/share/doc" \
  "$root/usr/share/man" "$root/usr/share/locale"
mkdir -p "$root/runs"

tar -C "$root" -c . | docker import \
  --change 'USER 10001:10001' \
  --change 'ENV HOME=/tmp' \
  --change 'WORKDIR /runs' \
  --change 'EXPOSE 6006' \
  --change 'ENTRYPOINT ["/opt/tensorboard/bin/tensorboard"]' \
  --change 'CMD ["--logdir", "/runs", "--host", "0.0.0.0", "--port", "6006"]' \
  - "$tag" >/dev/null
docker run --rm "$tag" --version_tb
