#!/bin/sh
# System packages the test suite and the real-shape data need (Debian/Ubuntu), installed idempotently:
#   sweethome3d-furniture  820 textured OBJ models in five .sh3f zip catalogs under /usr/share/sweethome3d/furniture
#                          (chairs, tables, cars for tow3d_warp.data.sweethome; CC0 / CC-BY-3.0, see docs/MODELS.md)
#   chromium               Debian's Chromium at /usr/bin/chromium, driven headless through playwright by the browser
#                          editor's test (tests/test_serve.py, `tow3d serve`); with fonts-liberation for the page's
#                          text. Never `playwright install`: it downloads a browser of its own.
# Skips what is already there. Without root (or without apt-get) it says so and exits 0: the tests that need the
# packages then skip with the install command in their reason. In CI (CI=true) a failed install exits 1.
set -u

FURNITURE_DIR=/usr/share/sweethome3d/furniture
CHROMIUM=/usr/bin/chromium

NEED=""
if [ -d "$FURNITURE_DIR" ] && ls "$FURNITURE_DIR"/*.sh3f >/dev/null 2>&1; then
    echo "install-system-deps: sweethome3d-furniture already installed ($FURNITURE_DIR)"
else
    NEED="$NEED sweethome3d-furniture"
fi
if [ -x "$CHROMIUM" ]; then
    echo "install-system-deps: chromium already installed ($CHROMIUM)"
else
    NEED="$NEED chromium"
fi
[ -z "$NEED" ] && exit 0
NEED=${NEED# }

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-system-deps: apt-get not found; install the Debian package(s) $NEED by hand" \
         "(or set TOW3D_SWEETHOME_DIR to a folder of .sh3f catalogs). Tests that need them will skip."
    exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
        SUDO="sudo -n"
    else
        echo "install-system-deps: not root; to install them run:" \
             "sudo apt-get update && sudo apt-get install -y $NEED." \
             "Tests that need them will skip."
        exit 0
    fi
fi

export DEBIAN_FRONTEND=noninteractive
UPDATED=0

# install_packages NAME PACKAGE...: apt-get install, refreshing stale or missing package lists once on failure
install_packages() {
    name=$1
    shift
    if $SUDO apt-get install -y -q --no-install-recommends "$@" >/dev/null 2>&1; then
        return 0
    fi
    if [ "$UPDATED" -eq 0 ]; then
        $SUDO apt-get update -q >/dev/null 2>&1 || true
        UPDATED=1
    fi
    if $SUDO apt-get install -y -q --no-install-recommends "$@"; then
        return 0
    fi
    echo "install-system-deps: apt-get install $* failed; tests that need $name will skip."
    return 1
}

FAILED=0
for pkg in $NEED; do
    case $pkg in
        sweethome3d-furniture)
            echo "install-system-deps: installing sweethome3d-furniture (about 120 MB) ..."
            if install_packages sweethome3d-furniture sweethome3d-furniture; then
                echo "install-system-deps: installed $(ls "$FURNITURE_DIR"/*.sh3f | wc -l) catalogs in $FURNITURE_DIR"
            else
                FAILED=1
            fi
            ;;
        chromium)
            echo "install-system-deps: installing chromium (headless browser for tests/test_serve.py) ..."
            if install_packages chromium chromium fonts-liberation && [ -x "$CHROMIUM" ]; then
                echo "install-system-deps: installed $("$CHROMIUM" --version 2>/dev/null | head -n 1) at $CHROMIUM"
            else
                [ -x "$CHROMIUM" ] || echo "install-system-deps: $CHROMIUM is still missing after the install."
                FAILED=1
            fi
            ;;
    esac
done

# in CI the packages must be there: a skipped test would hide a broken install step
if [ "$FAILED" -ne 0 ] && [ "${CI:-}" = "true" ]; then
    exit 1
fi
exit 0
