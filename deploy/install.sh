#!/bin/sh
# Installs the wavecrab stack as systemd services, or removes it.
#
#   deploy/install.sh [--root DIR] [--bin DIR] [--no-user]     install
#   deploy/install.sh [--root DIR] --uninstall                  remove (keeps recordings and config)
#
# --root DIR stages everything under DIR (for packaging, images and tests); --bin DIR takes
# the binaries from DIR (default: target/release of this checkout). The config under
# /etc/wavecrab and the iceoryx2 config are installed only where none exists yet: an
# installed robot's settings are never overwritten. Run as root for a real install.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
root=""
bin="$here/../target/release"
uninstall=0
make_user=1
while [ $# -gt 0 ]; do
    case "$1" in
        --root) root="${2:?--root needs a folder}"; shift 2 ;;
        --bin) bin="${2:?--bin needs a folder}"; shift 2 ;;
        --uninstall) uninstall=1; shift ;;
        --no-user) make_user=0; shift ;;
        -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done

services="coordinator servo-bridge contact-monitor logger telemetry"
units="$root/etc/systemd/system"
has_systemd=0
if [ -z "$root" ] && [ -d /run/systemd/system ]; then has_systemd=1; fi

if [ "$uninstall" = 1 ]; then
    if [ "$has_systemd" = 1 ]; then
        systemctl disable --now wavecrab.target >/dev/null 2>&1 || true
    fi
    for s in $services; do
        rm -f "$root/usr/local/bin/wavecrab-$s" "$units/wavecrab-$s.service"
    done
    rm -f "$root/usr/local/bin/wavecrab" "$units/wavecrab.target" "$root/usr/lib/tmpfiles.d/wavecrab.conf"
    rm -rf "$root/usr/local/share/doc/wavecrab"
    if [ "$has_systemd" = 1 ]; then systemctl daemon-reload; fi
    echo "wavecrab removed; kept /etc/wavecrab, /etc/iceoryx2/iceoryx2.toml and /var/lib/wavecrab (recordings)"
    exit 0
fi

for s in $services; do
    if [ ! -x "$bin/wavecrab-$s" ]; then
        echo "install.sh: $bin/wavecrab-$s is missing: build first (cargo build --release --workspace) or pass --bin" >&2
        exit 2
    fi
done
# The configuration must be valid before anything is installed or started: each service
# runs every check of its start (keys, ranges, scenario, hardware and bus budgets) with
# --check-config, from the binaries about to be installed, on the installed configuration
# (or, on a first install, the one about to be installed). A bad value stops the install
# here, with its file, line and key, and nothing is installed.
conf="$root/etc/wavecrab/wavecrab.toml"
check_conf="$conf"
[ -e "$check_conf" ] || check_conf="$here/etc/wavecrab.toml"
# The scenario the configuration names, as it will be under --root (the default one is
# installed below from scenarios/o-type.toml).
scen=$(sed -n 's/^[[:space:]]*scenario[[:space:]]*=[[:space:]]*"\(.*\)".*/\1/p' "$check_conf" | head -n 1)
scen_arg=""
if [ -n "$scen" ]; then
    if [ -e "$root$scen" ]; then
        scen_arg="$root$scen"
    elif [ "$scen" = /etc/wavecrab/scenario.toml ]; then
        scen_arg="$here/../scenarios/o-type.toml"
    fi
fi
for s in $services; do
    set -- --config "$check_conf" --check-config
    if [ -n "$scen_arg" ] && [ "$s" != contact-monitor ]; then set -- "$@" --scenario "$scen_arg"; fi
    if ! "$bin/wavecrab-$s" "$@"; then
        echo "install.sh: $check_conf: fix the error above, then run install.sh again (nothing was installed)" >&2
        exit 2
    fi
done

install -d "$root/usr/local/bin" "$units" "$root/usr/lib/tmpfiles.d" "$root/etc/wavecrab" \
    "$root/etc/iceoryx2" "$root/usr/local/share/doc/wavecrab" "$root/var/lib/wavecrab"
for s in $services; do
    install -m 0755 "$bin/wavecrab-$s" "$root/usr/local/bin/wavecrab-$s"
    install -m 0644 "$here/systemd/wavecrab-$s.service" "$units/wavecrab-$s.service"
done
if [ -x "$bin/wavecrab" ]; then install -m 0755 "$bin/wavecrab" "$root/usr/local/bin/wavecrab"; fi
install -m 0644 "$here/systemd/wavecrab.target" "$units/wavecrab.target"
install -m 0644 "$here/etc/tmpfiles.conf" "$root/usr/lib/tmpfiles.d/wavecrab.conf"
install -m 0644 "$here/../README.md" "$here/../ARCHITECTURE.md" "$root/usr/local/share/doc/wavecrab/"
[ -e "$conf" ] || install -m 0640 "$here/etc/wavecrab.toml" "$conf"
[ -e "$root/etc/wavecrab/scenario.toml" ] || install -m 0640 "$here/../scenarios/o-type.toml" "$root/etc/wavecrab/scenario.toml"
[ -e "$root/etc/iceoryx2/iceoryx2.toml" ] || install -m 0644 "$here/etc/iceoryx2.toml" "$root/etc/iceoryx2/iceoryx2.toml"

if [ "$make_user" = 1 ]; then
    if [ -n "$root" ]; then
        # Staged: the user is declared for systemd-sysusers, created when the image boots.
        install -d "$root/usr/lib/sysusers.d"
        echo 'u wavecrab - "wavecrab control stack" /var/lib/wavecrab' > "$root/usr/lib/sysusers.d/wavecrab.conf"
    elif ! id wavecrab >/dev/null 2>&1; then
        useradd --system --home-dir /var/lib/wavecrab --shell /usr/sbin/nologin wavecrab
    fi
fi
if [ -z "$root" ]; then
    chown -R wavecrab:wavecrab /var/lib/wavecrab
    chgrp wavecrab /etc/wavecrab/wavecrab.toml /etc/wavecrab/scenario.toml
fi
if [ "$has_systemd" = 1 ]; then
    systemd-tmpfiles --create /usr/lib/tmpfiles.d/wavecrab.conf
    systemctl daemon-reload
    echo "installed: start with systemctl start wavecrab.target (enable it to start at boot)"
else
    echo "installed under ${root:-/}"
fi
