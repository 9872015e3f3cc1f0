#!/usr/bin/env bash
# Write one Zenoh client config per service from a host config and the password dictionary.
#
#   deploy/zenoh/make-service-configs.sh [--test] HOST_CONFIG USERS_FILE OUTDIR USER...
#   e.g. (host A, as root):
#   deploy/zenoh/make-service-configs.sh deploy/zenoh/host-a.json5 /etc/pts-rig/zenoh/users.txt \
#       /etc/pts-rig/zenoh camera controller recorder operator
#
# USER is a service name, or "operator" for the CLI (rig status/estop/trial --zenoh-config OUTDIR).
# A password of the shipped example dictionary (EXAMPLE-...) is refused (exit 2): anyone who has
# this repository knows it. --test allows it (the test suite's throw-away router only).
#
# OUTDIR/<service>.json5 = HOST_CONFIG with @USER@/@PASSWORD@ set to the service's line of
# USERS_FILE ("user:password"). Run as root, each file is given to its service's user
# (pts-rig-<service>) with mode 0400, so no service can read another's password.
set -euo pipefail

die() { echo "make-service-configs: $*" >&2; exit 2; }
allow_example=0
if [ "${1:-}" = "--test" ]; then allow_example=1; shift; fi
[ $# -ge 4 ] || die "usage: $0 [--test] HOST_CONFIG USERS_FILE OUTDIR USER..."
host=$1 users=$2 out=$3; shift 3
[ -r "$host" ] || die "cannot read $host"
[ -r "$users" ] || die "cannot read $users"
grep -q '@USER@' "$host" && grep -q '@PASSWORD@' "$host" || die "$host has no @USER@/@PASSWORD@ placeholders"
mkdir -p "$out"
umask 077
for svc in "$@"; do
    [[ $svc =~ ^[a-z][a-z0-9_-]*$ ]] || die "bad service name: $svc"
    line=$(grep -m1 "^$svc:" "$users") || die "no entry for $svc in $users"
    pw=${line#*:}
    # Restricting the alphabet keeps sed and JSON5 quoting trivial; openssl rand -hex fits.
    [[ $pw =~ ^[A-Za-z0-9._~+-]{8,}$ ]] || die "password of $svc: use 8+ characters of [A-Za-z0-9._~+-]"
    if [[ $pw == EXAMPLE-* ]] && [ "$allow_example" != 1 ]; then
        die "$svc has the example password from users.example.txt: set a real one (openssl rand -hex 16)"
    fi
    sed -e "s/@USER@/$svc/g" -e "s/@PASSWORD@/$pw/g" "$host" >"$out/$svc.json5.tmp"
    chmod 0400 "$out/$svc.json5.tmp"
    if [ "$(id -u)" = 0 ] && id "pts-rig-$svc" >/dev/null 2>&1; then
        chown "pts-rig-$svc:root" "$out/$svc.json5.tmp"
    fi
    mv -f "$out/$svc.json5.tmp" "$out/$svc.json5"
    echo "make-service-configs: wrote $out/$svc.json5" >&2
done
