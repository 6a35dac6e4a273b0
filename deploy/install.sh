#!/usr/bin/env bash
# Install piezo-ilc from its wheel as a systemd service (run as root; docs/deploy.md).
#
#   deploy/install.sh [--wheel FILE] [--root DIR] [--prefix DIR] [--python PYTHON]
#                     [--pip-args ARGS] [--vcan] [--enable] [--no-check]
#
#   --wheel FILE     the piezo_ilc wheel (default: the newest dist/piezo_ilc-*.whl of this
#                    source tree; build it with `python3 -m pip wheel --no-deps -w dist .`)
#   --root DIR       install under DIR instead of / (default $DESTDIR or /): a staging
#                    root for a test; a venv is not relocatable, so use it where it lands
#   --prefix DIR     where the program goes (default /opt/piezo-ilc: DIR/.venv, DIR/docs)
#   --python PYTHON  the interpreter the venv is made from (default python3, >= 3.11)
#   --pip-args ARGS  extra pip install arguments, e.g. "--no-index --find-links wheels/"
#   --vcan           also install the systemd-networkd files of a virtual bus vcan0
#   --enable         systemctl enable --now systemd-networkd and piezo-ilc at the end
#   --no-check       skip running the installed `piezo-ilc --version` and `daemon --check`
#
# Installs: PREFIX/.venv (the wheel and its dependencies), /etc/sysusers.d/piezo-ilc.conf
# (the user piezo-ilc, created now by systemd-sysusers), /etc/piezo-ilc/piezo-ilc.toml
# (from deploy/piezo-ilc.example.toml, root:piezo-ilc 0640), /etc/systemd/system/
# piezo-ilc.service, /etc/systemd/network/80-can0.{network,link}. The ledger directory
# /var/lib/piezo-ilc and the recordings' /var/log/piezo-ilc are made by systemd at start
# (StateDirectory=, LogsDirectory=). An existing configuration or network file that
# differs is kept; the new one is written beside it as FILE.new. Exit 2: bad usage.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
source_tree=$(dirname "$here")
root=${DESTDIR:-/}
prefix=/opt/piezo-ilc
python=python3
wheel=
pip_args=
vcan=no
enable=no
check=yes

usage() {
    awk 'NR > 1 && /^#/ { print; next } NR > 1 { exit }' "$0" >&2
    exit 2
}
say() { printf 'install: %s\n' "$*"; }
die() { printf 'install: %s\n' "$*" >&2; exit 1; }

while [ $# -gt 0 ]; do
    case "$1" in
    --wheel) [ $# -ge 2 ] || usage; wheel=$2; shift 2 ;;
    --root) [ $# -ge 2 ] || usage; root=$2; shift 2 ;;
    --prefix) [ $# -ge 2 ] || usage; prefix=$2; shift 2 ;;
    --python) [ $# -ge 2 ] || usage; python=$2; shift 2 ;;
    --pip-args) [ $# -ge 2 ] || usage; pip_args=$2; shift 2 ;;
    --vcan) vcan=yes; shift ;;
    --enable) enable=yes; shift ;;
    --no-check) check=no; shift ;;
    -h | --help) usage ;;
    *) printf 'install: unknown argument %s\n' "$1" >&2; usage ;;
    esac
done
case "$prefix" in /*) ;; *) die "--prefix must be an absolute path, got $prefix" ;; esac
root=${root%/}
umask 022

if [ -z "$wheel" ]; then
    wheel=$(ls -t "$source_tree"/dist/piezo_ilc-*.whl 2>/dev/null | head -n 1 || true)
    [ -n "$wheel" ] || die "no wheel in $source_tree/dist: build one with
  python3 -m pip wheel --no-deps -w dist $source_tree   (or pass --wheel FILE)"
fi
[ -f "$wheel" ] || die "no such wheel: $wheel"
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
    || die "$python is not Python 3.11 or newer (pass --python)"

# install_file SOURCE DEST MODE [keep]: copy; with "keep", an existing DEST that differs
# stays as it is (an administrator's edits) and the new file goes to DEST.new.
install_file() {
    local source=$1 dest=$root$2 mode=$3 keep=${4:-}
    mkdir -p "$(dirname "$dest")"
    if [ "$keep" = keep ] && [ -e "$dest" ] && ! cmp -s "$source" "$dest"; then
        install -m "$mode" "$source" "$dest.new"
        say "kept $2 (it differs from the new one: compare with $2.new)"
    else
        install -m "$mode" "$source" "$dest"
        say "wrote $2"
    fi
}

venv=$root$prefix/.venv
say "creating $prefix/.venv with $("$python" -c 'import sys; print(sys.executable)')"
mkdir -p "$root$prefix"
"$python" -m venv "$venv"
"$venv/bin/python" -m pip uninstall -q -y piezo-ilc >/dev/null 2>&1 || true
# shellcheck disable=SC2086  # pip_args is a list of words on purpose
"$venv/bin/python" -m pip install -q --disable-pip-version-check $pip_args "$wheel"
say "installed $(basename "$wheel") into $prefix/.venv"
for doc in deploy.md operator.md daemon.md; do
    [ -f "$source_tree/docs/$doc" ] && install_file "$source_tree/docs/$doc" "$prefix/docs/$doc" 644
done
[ -f "$source_tree/LICENSE" ] && install_file "$source_tree/LICENSE" "$prefix/LICENSE" 644

install_file "$here/piezo-ilc.sysusers.conf" /etc/sysusers.d/piezo-ilc.conf 644
if [ "$root" != "" ]; then
    say "not creating the user under $root (systemd-sysusers runs on the target at boot)"
elif command -v systemd-sysusers >/dev/null; then
    systemd-sysusers /etc/sysusers.d/piezo-ilc.conf
    say "user piezo-ilc: $(id piezo-ilc)"
else
    die "no systemd-sysusers: create the system user piezo-ilc (home /var/lib/piezo-ilc)"
fi

mkdir -p "$root/etc/piezo-ilc"
chmod 750 "$root/etc/piezo-ilc"
install_file "$here/piezo-ilc.example.toml" /etc/piezo-ilc/piezo-ilc.toml 640 keep
if getent group piezo-ilc >/dev/null && [ "$root" = "" ]; then
    chgrp piezo-ilc /etc/piezo-ilc /etc/piezo-ilc/piezo-ilc.toml
fi

unit=$(mktemp)
trap 'rm -f "$unit"' EXIT
sed "s#/opt/piezo-ilc#$prefix#g" "$here/piezo-ilc.service" >"$unit"
install_file "$unit" /etc/systemd/system/piezo-ilc.service 644
for file in 80-can0.network 80-can0.link; do
    install_file "$here/systemd-networkd/$file" "/etc/systemd/network/$file" 644 keep
done
if [ "$vcan" = yes ]; then
    for file in 80-vcan0.netdev 80-vcan0.network; do
        install_file "$here/systemd-networkd/$file" "/etc/systemd/network/$file" 644 keep
    done
fi

if [ "$check" = yes ]; then
    say "$("$venv/bin/piezo-ilc" --version)"
    # The example names can0 and /var/lib/piezo-ilc; --check opens neither, only validates.
    "$venv/bin/piezo-ilc" daemon --config "$root/etc/piezo-ilc/piezo-ilc.toml" --check \
        || die "the configuration /etc/piezo-ilc/piezo-ilc.toml does not validate (above)"
fi

booted=no
[ "$root" = "" ] && [ -d /run/systemd/system ] && booted=yes
if [ "$booted" = yes ]; then
    systemctl daemon-reload
    networkctl reload 2>/dev/null || true
fi
if [ "$enable" = yes ]; then
    [ "$booted" = yes ] || die "--enable needs a system booted with systemd and --root /"
    systemctl enable --now systemd-networkd.service
    systemctl enable --now piezo-ilc.service
    say "started: systemctl status piezo-ilc; journalctl -u piezo-ilc"
else
    say "next: edit /etc/piezo-ilc/piezo-ilc.toml (actuators, bus, ledger) and the bit rates"
    say "      in /etc/systemd/network/80-can0.network, then"
    say "      systemctl enable --now systemd-networkd piezo-ilc"
fi
