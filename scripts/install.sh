#!/bin/sh
# Install roverd as a systemd service: `sudo make install`, or `sudo scripts/install.sh`.
#
#   PREFIX/venv/bin/roverd          a virtualenv with roverd from this source tree (PREFIX=/opt/roverd)
#   BINDIR/roverd                   symlink to it, so `roverd doctor` works in a shell (BINDIR=/usr/local/bin)
#   /etc/roverd/roverd.toml         the config; an edited one is never overwritten (new default: .dist beside it)
#   /etc/roverd/roverd.env          ROVERD_TOKEN, generated once, mode 0640 root:roverd (not with DESTDIR)
#   UNITDIR/roverd.service          the unit (UNITDIR=/etc/systemd/system; packages use /lib/systemd/system)
#   UDEVDIR/99-roverd.rules         /dev/arduino (UDEVDIR=/etc/udev/rules.d)
#   the `roverd` system user, systemctl daemon-reload, udevadm reload: only for a real install (no DESTDIR)
#
# Safe to run again: that is how roverd is updated (git pull && sudo make install); a running service is
# restarted on the new version. DESTDIR stages everything under a directory for packaging; the paths written
# into the unit, the launcher and the venv's scripts are the final ones, without DESTDIR.
#
# Options: --no-venv (or ROVERD_INSTALL_NO_PIP=1): create the virtualenv without pip and do not install roverd
# into it (tests, or a packager who fills it another way). --src DIR: the source tree (default: this script's).
set -eu

say() { printf 'install: %s\n' "$*"; }
warn() { printf 'install: warning: %s\n' "$*" >&2; }
die() { printf 'install: error: %s\n' "$*" >&2; exit 1; }

SRC=${ROVERD_SRC:-$(cd "$(dirname "$0")/.." && pwd)}
NO_PIP=${ROVERD_INSTALL_NO_PIP:-0}
while [ $# -gt 0 ]; do
    case $1 in
        --no-venv) NO_PIP=1 ;;
        --src) [ $# -ge 2 ] || die "--src needs a directory"; SRC=$2; shift ;;
        -h|--help) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
    shift
done

DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/opt/roverd}
BINDIR=${BINDIR:-/usr/local/bin}
UNITDIR=${UNITDIR:-/etc/systemd/system}
UDEVDIR=${UDEVDIR:-/etc/udev/rules.d}
PYTHON=${PYTHON:-python3}
CONFDIR=/etc/roverd  # fixed: the unit's ConfigurationDirectory=roverd and ExecStart name it
VENV=$PREFIX/venv

case $PREFIX in /*) ;; *) die "PREFIX must be an absolute path (got $PREFIX)" ;; esac
SRC=$(cd "$SRC" && pwd) || die "source tree $SRC not found"
for f in etc/roverd.toml etc/99-roverd.rules systemd/roverd.service pyproject.toml; do
    [ -f "$SRC/$f" ] || die "$SRC/$f is missing: run this from the roverd source tree"
done
if [ -z "$DESTDIR" ] && [ "$(id -u)" != 0 ]; then
    die "a system install needs root: sudo make install (or set DESTDIR=DIR to stage into DIR)"
fi
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
    || die "$PYTHON is missing or older than 3.11: sudo apt-get install python3 python3-venv"

umask 022
MANIFEST=$DESTDIR$PREFIX/install-manifest
manifest_tmp=$(mktemp)
trap 'rm -f "$manifest_tmp"' EXIT
record() { printf '%s\n' "$1" >>"$manifest_tmp"; }

# install_file SRC DEST MODE: copy unless identical; says what happened.
install_file() {
    if [ -f "$DESTDIR$2" ] && cmp -s "$1" "$DESTDIR$2"; then
        say "$2: up to date"
    else
        mkdir -p "$(dirname "$DESTDIR$2")"
        install -m "$3" "$1" "$DESTDIR$2"
        say "$2: installed"
    fi
    chmod "$3" "$DESTDIR$2"
    record "$2"
}

# --- the virtualenv ---------------------------------------------------------------------------------------
DVENV=$DESTDIR$VENV
if [ -e "$DVENV" ] && ! "$DVENV/bin/python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    # A Debian upgrade replaced the Python the venv was made with: make a fresh one.
    warn "$VENV does not run (Python upgraded?): recreating it"
    rm -rf "$DVENV"
fi
if [ ! -e "$DVENV/bin/python" ]; then
    mkdir -p "$(dirname "$DVENV")"
    if [ "$NO_PIP" = 1 ]; then
        "$PYTHON" -m venv --without-pip "$DVENV" || die "cannot create $VENV: sudo apt-get install python3-venv"
    else
        "$PYTHON" -m venv "$DVENV" || die "cannot create $VENV: sudo apt-get install python3-venv"
    fi
    say "$VENV: created"
else
    say "$VENV: exists"
fi
if [ "$NO_PIP" = 1 ]; then
    say "$VENV: roverd not installed into it (--no-venv / ROVERD_INSTALL_NO_PIP=1)"
else
    say "$VENV: installing roverd from $SRC (pip; the first time downloads numpy, scipy, numba: minutes)"
    # pip reinstalls a local source tree every time, so a re-run after `git pull` is the update. On a terminal
    # pip shows what it downloads and builds, with its progress bars; in a log it stays quiet.
    quiet=--quiet
    if [ -t 1 ]; then quiet=; fi
    # shellcheck disable=SC2086 # $quiet is empty or one word
    "$DVENV/bin/python" -m pip install $quiet --disable-pip-version-check "$SRC" \
        || die "pip could not install roverd into $VENV (network? see the messages above)"
    # The filters' kernels compiled ahead of time, beside the package (the daemon runs them without numba;
    # without a C compiler it runs numpy, a few percent of a core more).
    "$DVENV/bin/python" -m roverd.core.kernels_aot --if-missing \
        || say "roverd's filter kernels not compiled: the daemon runs its numpy filter"
fi
if [ -n "$DESTDIR" ]; then
    # venv and pip write the staging path into shebangs and activate scripts; the package lands at $VENV.
    grep -lF "$DVENV" "$DVENV"/bin/* "$DVENV/pyvenv.cfg" 2>/dev/null | while IFS= read -r f; do
        [ -L "$f" ] || sed -i "s|$DVENV|$VENV|g" "$f"
    done
fi
record "$VENV/"

mkdir -p "$DESTDIR$BINDIR"
ln -sfn "$VENV/bin/roverd" "$DESTDIR$BINDIR/roverd"
say "$BINDIR/roverd -> $VENV/bin/roverd"
record "$BINDIR/roverd"

install_file "$SRC/docs/operations.md" "$PREFIX/docs/operations.md" 0644
install_file "$SRC/docs/hardware.md" "$PREFIX/docs/hardware.md" 0644

# --- the config -------------------------------------------------------------------------------------------
# $PREFIX/share/roverd.toml.default is the default as last installed: a config still equal to it was never
# edited and may follow the new default; any other config is the user's and stays untouched.
CONF=$CONFDIR/roverd.toml
LAST_DEFAULT=$DESTDIR$PREFIX/share/roverd.toml.default
NEW_DEFAULT=$SRC/etc/roverd.toml
mkdir -p "$DESTDIR$CONFDIR"
if [ ! -e "$DESTDIR$CONF" ]; then
    install -m 0644 "$NEW_DEFAULT" "$DESTDIR$CONF"
    say "$CONF: installed (the annotated default: edit arduino.port, phone.urls, api.host)"
elif cmp -s "$DESTDIR$CONF" "$NEW_DEFAULT"; then
    say "$CONF: up to date"
    rm -f "$DESTDIR$CONF.dist"
elif [ -f "$LAST_DEFAULT" ] && cmp -s "$DESTDIR$CONF" "$LAST_DEFAULT"; then
    install -m 0644 "$NEW_DEFAULT" "$DESTDIR$CONF"
    rm -f "$DESTDIR$CONF.dist"
    say "$CONF: updated to the new default (it was not edited)"
else
    install -m 0644 "$NEW_DEFAULT" "$DESTDIR$CONF.dist"
    say "$CONF: kept (edited); the new default is $CONF.dist: compare with diff -u $CONF $CONF.dist"
fi
if [ -e "$DESTDIR$CONF.dist" ]; then record "$CONF.dist"; fi
mkdir -p "$(dirname "$LAST_DEFAULT")"
install -m 0644 "$NEW_DEFAULT" "$LAST_DEFAULT"
record "$PREFIX/share/roverd.toml.default"

# --- unit and udev rule -----------------------------------------------------------------------------------
unit_tmp=$(mktemp)
trap 'rm -f "$manifest_tmp" "$unit_tmp"' EXIT
sed "s|/opt/roverd|$PREFIX|g" "$SRC/systemd/roverd.service" >"$unit_tmp"
install_file "$unit_tmp" "$UNITDIR/roverd.service" 0644
install_file "$SRC/etc/99-roverd.rules" "$UDEVDIR/99-roverd.rules" 0644

mkdir -p "$(dirname "$MANIFEST")"
sort -u "$manifest_tmp" >"$MANIFEST"

if [ -n "$DESTDIR" ]; then
    say "staged into $DESTDIR (no user created, no token generated, systemd and udev not reloaded)"
    exit 0
fi

# --- the live system --------------------------------------------------------------------------------------
if ! getent passwd roverd >/dev/null; then
    useradd --system --user-group --home-dir /var/lib/roverd --no-create-home \
        --shell /usr/sbin/nologin --comment "roverd rover daemon" roverd
    say "user roverd: created"
else
    say "user roverd: exists"
fi
if getent group dialout >/dev/null; then
    # The unit adds dialout itself; this lets `sudo -u roverd roverd doctor` see the port as the service does.
    usermod -aG dialout roverd
fi

ENVFILE=$CONFDIR/roverd.env
if [ ! -e "$ENVFILE" ]; then
    token=$("$PYTHON" -c 'import secrets; print(secrets.token_urlsafe(18))')
    (umask 077; printf '# Environment of roverd.service. The page: http://HOST:8080/#token=%s\nROVERD_TOKEN=%s\n' \
        "$token" "$token" >"$ENVFILE")
    say "$ENVFILE: created with a new API token (sudo cat $ENVFILE shows it)"
else
    say "$ENVFILE: kept"
fi
chgrp roverd "$ENVFILE"
chmod 0640 "$ENVFILE"

if [ -x "$VENV/bin/roverd" ] && ! "$VENV/bin/roverd" config check "$CONF" >/dev/null 2>&1; then
    warn "$CONF has errors for this version of roverd:"
    "$VENV/bin/roverd" config check "$CONF" || true
fi

if command -v udevadm >/dev/null; then
    if udevadm control --reload 2>/dev/null; then
        udevadm trigger --action=add --subsystem-match=tty 2>/dev/null || true
        say "udev: rules reloaded (/dev/arduino appears for a plugged-in board)"
    else
        warn "udevadm control --reload failed (no udev here?); replug the Arduino after booting normally"
    fi
fi
if command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    say "systemd: reloaded"
    if systemctl is-active --quiet roverd; then
        systemctl restart roverd
        say "roverd.service: restarted on the new version"
    fi
else
    warn "systemd is not running here: the unit is installed but was not loaded"
fi

cat <<EOF

Next:
  roverd doctor                          # checks the Arduino, permissions, phone, ports, config
  sudo systemctl enable --now roverd     # start now and at every boot
  journalctl -u roverd -f                # the log; the page is http://HOST:8080/#token=... (token in $ENVFILE)
  sudo usermod -aG dialout \$USER         # once, to use the serial port from your own shell (log out and in)
Guide: $PREFIX/docs/operations.md
EOF
