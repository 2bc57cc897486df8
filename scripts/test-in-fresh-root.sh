#!/usr/bin/env bash
# Run the README's test command as a new user would: on a fresh clone of HEAD, in a bare Debian
# root that has none of the system packages the setup may install (a chroot in a private mount
# namespace; it shares this machine's network, for the package registries and loopback).
#
#   sudo bash scripts/test-in-fresh-root.sh [--user] [--keep] [-- PYTEST-ARGUMENTS]
#
# --user runs it as an unprivileged user (so nothing can be installed with apt), --keep leaves
# the root in place. Needs root, mmdebstrap and unshare; the bare root (Debian bookworm, minbase,
# with python3, venv, pip, git and ca-certificates) is cached in $PLATOON_ROOT_CACHE.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
as_user=0 keep=0
while [ $# -gt 0 ]; do
  case "$1" in
    --user) as_user=1 ;;
    --keep) keep=1 ;;
    --) shift; break ;;
    *) echo "usage: $0 [--user] [--keep] [-- PYTEST-ARGUMENTS]" >&2; exit 2 ;;
  esac
  shift
done
[ "$(id -u)" = 0 ] || { echo "$0: needs root (chroot, mounts)" >&2; exit 2; }
command -v mmdebstrap >/dev/null || { echo "$0: needs mmdebstrap (apt-get install mmdebstrap)" >&2; exit 2; }

cache="${PLATOON_ROOT_CACHE:-/var/cache/platoon-fresh-root}"
tarball="$cache/bookworm-minbase.tar"
if [ ! -f "$tarball" ]; then
  mkdir -p "$cache"
  mmdebstrap --quiet --format=tar --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates,git \
    bookworm "$tarball.partial"
  mv "$tarball.partial" "$tarball"
fi

work="$(mktemp -d /tmp/platoon-fresh-root.XXXXXX)"
cleanup() { [ "$keep" = 1 ] && echo "kept $work" >&2 || rm -rf --one-file-system "$work"; }
trap cleanup EXIT
tar -xf "$tarball" -C "$work"
# This machine's view of the network: its resolver and the CA bundle its registries are reached with.
cp /etc/resolv.conf "$work/etc/resolv.conf"
[ -f /etc/ssl/certs/ca-certificates.crt ] && cp /etc/ssl/certs/ca-certificates.crt "$work/etc/ssl/certs/"
git clone --quiet "$repo" "$work/src"
runner="bash scripts/test.sh $*"
if [ "$as_user" = 1 ]; then
  chroot "$work" useradd --create-home --uid 4242 tester
  chroot "$work" chown -R tester: /src
  runner="setpriv --reuid=4242 --regid=4242 --init-groups env HOME=/home/tester $runner"
fi
echo "fresh root in $work: ${runner}" >&2
# A private mount namespace: /proc, /dev and /sys of the chroot vanish with it, also on failure.
unshare --mount --fork bash -c '
  set -e
  root=$1; shift
  mount --make-rprivate /
  mount -t proc proc "$root/proc"
  mount --rbind /dev "$root/dev"
  mount --rbind /sys "$root/sys"
  exec chroot "$root" env -i PATH=/usr/local/bin:/usr/bin:/bin HOME=/root LANG=C.UTF-8 CI="${CI:-}" \
    bash -c "cd /src && $*"
' fresh-root "$work" "$runner"
