#!/bin/sh
# System packages the test suite and the real-shape data need (Debian/Ubuntu), installed idempotently:
#   sweethome3d-furniture  820 textured OBJ models in five .sh3f zip catalogs under /usr/share/sweethome3d/furniture
#                          (chairs, tables, cars for tow3d_warp.data.sweethome; CC0 / CC-BY-3.0, see docs/MODELS.md)
# Skips what is already there. Without root (or without apt-get) it says so and exits 0: the tests that need the
# data then skip with the install command in their reason.
set -u

FURNITURE_DIR=/usr/share/sweethome3d/furniture

if [ -d "$FURNITURE_DIR" ] && ls "$FURNITURE_DIR"/*.sh3f >/dev/null 2>&1; then
    echo "install-system-deps: sweethome3d-furniture already installed ($FURNITURE_DIR)"
    exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-system-deps: apt-get not found; install the Debian package sweethome3d-furniture by hand" \
         "(or set TOW3D_SWEETHOME_DIR to a folder of .sh3f catalogs). Tests that need it will skip."
    exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
        SUDO="sudo -n"
    else
        echo "install-system-deps: not root; to install the real-shape data run:" \
             "sudo apt-get update && sudo apt-get install -y sweethome3d-furniture." \
             "Tests that need it will skip."
        exit 0
    fi
fi

echo "install-system-deps: installing sweethome3d-furniture (about 120 MB) ..."
export DEBIAN_FRONTEND=noninteractive
if ! $SUDO apt-get install -y -q --no-install-recommends sweethome3d-furniture >/dev/null 2>&1; then
    # package lists may be missing or stale: refresh once and retry
    $SUDO apt-get update -q >/dev/null 2>&1 || true
    if ! $SUDO apt-get install -y -q --no-install-recommends sweethome3d-furniture; then
        echo "install-system-deps: apt-get install sweethome3d-furniture failed; tests that need it will skip."
        # in CI the data must be there: a skipped data test would hide a broken install step
        [ "${CI:-}" = "true" ] && exit 1
        exit 0
    fi
fi
echo "install-system-deps: installed $(ls "$FURNITURE_DIR"/*.sh3f | wc -l) catalogs in $FURNITURE_DIR"
