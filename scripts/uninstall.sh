#!/bin/sh
# Remove what scripts/install.sh installed: `sudo make uninstall` (add PURGE=1 for --purge).
#
# Removes the service (stopped and disabled first), the udev rule, the launcher, the virtualenv and the docs.
# Keeps, unless --purge: an edited /etc/roverd/roverd.toml, /etc/roverd/roverd.env (your token, so bookmarks
# keep working after a reinstall), the recordings in /var/lib/roverd and the roverd user.
# Same DESTDIR, PREFIX, BINDIR, UNITDIR and UDEVDIR as the install; the install's manifest
# (PREFIX/install-manifest) lists what it put where.
set -eu

say() { printf 'uninstall: %s\n' "$*"; }
die() { printf 'uninstall: error: %s\n' "$*" >&2; exit 1; }

PURGE=0
while [ $# -gt 0 ]; do
    case $1 in
        --purge) PURGE=1 ;;
        -h|--help) sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
    shift
done

DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/opt/roverd}
BINDIR=${BINDIR:-/usr/local/bin}
UNITDIR=${UNITDIR:-/etc/systemd/system}
UDEVDIR=${UDEVDIR:-/etc/udev/rules.d}
CONFDIR=/etc/roverd
MANIFEST=$DESTDIR$PREFIX/install-manifest

case $PREFIX in /*) ;; *) die "PREFIX must be an absolute path (got $PREFIX)" ;; esac
if [ -z "$DESTDIR" ] && [ "$(id -u)" != 0 ]; then
    die "removing a system install needs root: sudo make uninstall"
fi
live() { [ -z "$DESTDIR" ]; }

if live && command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
    if systemctl cat roverd.service >/dev/null 2>&1; then
        systemctl disable --now roverd.service 2>/dev/null || true
        say "roverd.service: stopped and disabled"
    fi
fi

paths=""
if [ -f "$MANIFEST" ]; then paths=$(cat "$MANIFEST"); fi
if [ -z "$paths" ]; then
    # No manifest (an install older than it, or already half removed): the default locations.
    paths="$PREFIX/venv/
$BINDIR/roverd
$PREFIX/docs/operations.md
$PREFIX/docs/hardware.md
$PREFIX/share/roverd.toml.default
$CONFDIR/roverd.toml.dist
$UNITDIR/roverd.service
$UDEVDIR/99-roverd.rules"
fi

# The config stays when edited, i.e. when it differs from the default as last installed.
CONF=$CONFDIR/roverd.toml
LAST_DEFAULT=$DESTDIR$PREFIX/share/roverd.toml.default
if [ -e "$DESTDIR$CONF" ]; then
    if [ "$PURGE" = 1 ]; then
        rm -f "$DESTDIR$CONF"
        say "$CONF: removed (--purge)"
    elif [ -f "$LAST_DEFAULT" ] && cmp -s "$DESTDIR$CONF" "$LAST_DEFAULT"; then
        rm -f "$DESTDIR$CONF"
        say "$CONF: removed (never edited)"
    else
        say "$CONF: kept (edited; --purge removes it)"
    fi
fi

printf '%s\n' "$paths" | while IFS= read -r p; do
    [ -n "$p" ] || continue
    case $p in
        "$PREFIX"/*|"$BINDIR/roverd"|"$UNITDIR/roverd.service"|"$UDEVDIR/99-roverd.rules"|"$CONFDIR"/*) ;;
        *) say "$p: not removed (outside what roverd installs)"; continue ;;
    esac
    target=$DESTDIR$p
    case $p in
        */)
            if [ -d "$target" ]; then rm -rf "$target"; say "$p: removed"; fi ;;
        *)
            if [ -e "$target" ] || [ -L "$target" ]; then rm -f "$target"; say "$p: removed"; fi ;;
    esac
done
rm -f "$MANIFEST"
# numba's compiled kernels (systemd's CacheDirectory): a cache, rebuilt on the next start
if [ -d "$DESTDIR/var/cache/roverd" ]; then rm -rf "$DESTDIR/var/cache/roverd"; say "/var/cache/roverd: removed"; fi

if [ "$PURGE" = 1 ]; then
    rm -f "$DESTDIR$CONFDIR/roverd.env"
    rm -rf "$DESTDIR/var/lib/roverd"
    say "$CONFDIR/roverd.env and /var/lib/roverd (recordings): removed (--purge)"
    if live && getent passwd roverd >/dev/null; then
        userdel roverd && say "user roverd: removed"
    fi
else
    if [ -e "$DESTDIR$CONFDIR/roverd.env" ]; then say "$CONFDIR/roverd.env: kept (--purge removes it)"; fi
    if [ -d "$DESTDIR/var/lib/roverd" ]; then say "/var/lib/roverd: kept (recordings; --purge removes it)"; fi
fi

# Empty directories that the install created; rmdir leaves anything that still has files.
for d in "$PREFIX/docs" "$PREFIX/share" "$PREFIX" "$CONFDIR"; do
    rmdir "$DESTDIR$d" 2>/dev/null || true
done

if live; then
    if command -v udevadm >/dev/null; then udevadm control --reload 2>/dev/null || true; fi
    if command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
        systemctl daemon-reload
        systemctl reset-failed roverd.service 2>/dev/null || true
    fi
fi
say "done"
