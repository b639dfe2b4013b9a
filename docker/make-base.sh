#!/usr/bin/env bash
# A base image for docker/Dockerfile made from Debian's own packages, for machines that reach
# a Debian mirror but no container registry (python:3.11-slim-bookworm cannot be pulled):
# debootstrap a minimal bookworm, add python3 (3.11), python3-venv and CA certificates, and
# import the tree into the local image store. Then build with it:
#
#   sudo docker/make-base.sh                                  # -> tetrapipe-base:bookworm
#   podman build --build-arg BASE_IMAGE=localhost/tetrapipe-base:bookworm \
#       -f docker/Dockerfile -t tetrapipe:cpu .
#
# Usage: docker/make-base.sh [IMAGE] (default tetrapipe-base:bookworm). Environment:
#   MIRROR   the Debian mirror (default: the first deb.debian.org-style URI of this machine's
#            apt sources, else http://deb.debian.org/debian)
#   ENGINE   podman (default when installed) or docker: the store the image is imported into
#   WORKDIR  where the tree is made (default: a fresh mktemp -d under /var/tmp; removed after)
# Needs root (debootstrap chroots), debootstrap, and podman or docker.
set -euo pipefail
IMAGE=${1:-tetrapipe-base:bookworm}
SUITE=bookworm

die() { echo "make-base: $*" >&2; exit 1; }
[ "$(id -u)" -eq 0 ] || die "run as root (debootstrap needs it)"
command -v debootstrap >/dev/null || die "debootstrap is not installed (apt-get install debootstrap)"
if [ -z "${ENGINE:-}" ]; then
    if command -v podman >/dev/null; then ENGINE=podman
    elif command -v docker >/dev/null; then ENGINE=docker
    else die "neither podman nor docker is installed"; fi
fi

if [ -z "${MIRROR:-}" ]; then
    # deb822 (/etc/apt/sources.list.d/*.sources: "URIs: ...") or one-line ("deb URI suite ...")
    MIRROR=$(grep -h -E '^\s*URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null \
               | awk '{print $2}' | grep -v -- '-security' | head -n1 || true)
    [ -n "$MIRROR" ] || MIRROR=$(grep -h -E '^\s*deb\s' /etc/apt/sources.list 2>/dev/null \
               | awk '{print $2}' | grep -v -- '-security' | head -n1 || true)
    MIRROR=${MIRROR:-http://deb.debian.org/debian}
fi

ROOTFS=${WORKDIR:-$(mktemp -d /var/tmp/tetrapipe-base.XXXXXX)}
trap 'rm -rf --one-file-system "$ROOTFS"' EXIT
echo "make-base: debootstrap $SUITE from $MIRROR into $ROOTFS" >&2
# python3 is Debian 12's 3.11; python3-venv gives `python3 -m venv` its ensurepip;
# ca-certificates for pip's HTTPS; the Dockerfile's apt-get installs the rest
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    "$SUITE" "$ROOTFS" "$MIRROR"

# what the chroot's apt reads inside the image: the same mirror, plus security updates
# when the mirror is Debian's own
{
    echo "deb $MIRROR $SUITE main"
    echo "deb $MIRROR $SUITE-updates main"
    case "$MIRROR" in
        http://deb.debian.org/debian|https://deb.debian.org/debian)
            echo "deb ${MIRROR%/debian}/debian-security $SUITE-security main";;
    esac
} > "$ROOTFS/etc/apt/sources.list"
# a smaller image: no package lists, no apt cache, no docs or man pages
rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/*.bin \
       "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/usr/share/doc/* "$ROOTFS"/usr/share/man/*
PYVER=$(chroot "$ROOTFS" python3 --version) || die "python3 does not run in the new tree"

tar --numeric-owner -C "$ROOTFS" -c . | "$ENGINE" import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["python3"]' \
    - "$IMAGE"
echo "make-base: $IMAGE ($PYVER)" >&2
