#!/usr/bin/env bash
# Make a private CA and the TLS certificates of a pts-rig Zenoh network with openssl.
#
#   deploy/tls/make-certs.sh OUTDIR [NAME_OR_IP ...]
#
# OUTDIR must be outside any git work tree (private keys never go near the repo) and must not
# already hold a CA key (nothing is overwritten). Every certificate's SAN has DNS:localhost and
# IP:127.0.0.1 (clients on the router's host connect by either); each extra argument is added as a
# DNS name, or as an IP if it looks like one: the lab name/address that host B connects to.
# rustls (Zenoh's TLS) checks the SAN only, never the CN.
#
# Writes: ca.crt ca.key         the CA (keep ca.key offline; only ca.crt is deployed)
#         router.crt router.key the router's server certificate (serverAuth)
#         client.crt client.key a client certificate (clientAuth), for mTLS (enable_mtls) only
set -euo pipefail

die() { echo "make-certs: $*" >&2; exit 2; }
[ $# -ge 1 ] || die "usage: $0 OUTDIR [NAME_OR_IP ...]"
out=$1; shift
command -v openssl >/dev/null || die "openssl not found"

# Check before creating anything: the nearest existing ancestor must not be in a git work tree.
probe=$out
while [ ! -d "$probe" ]; do probe=$(dirname "$probe"); done
if git -C "$probe" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
    die "$out is inside a git work tree; write certificates elsewhere (e.g. /etc/pts-rig/tls)"
fi
mkdir -p "$out"
out=$(cd "$out" && pwd -P)
[ ! -e "$out/ca.key" ] || die "$out/ca.key exists; refusing to overwrite (remove the directory first)"

san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
    if [[ $name =~ ^[0-9]+(\.[0-9]+){3}$ || $name == *:* ]]; then
        san+=",IP:$name"
    elif [[ $name =~ ^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]]; then
        san+=",DNS:$name"
    else
        die "not a host name or IP address: $name"
    fi
done

umask 077                        # keys are created 0600 and stay so
days_ca=3650 days_leaf=825       # 825 days: the longest leaf lifetime clients commonly accept
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

key "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days_ca" -subj "/CN=pts-rig CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$out/ca.crt"

leaf() {  # leaf NAME CN EXTENDED_KEY_USAGE
    key "$out/$1.key"
    openssl req -new -key "$out/$1.key" -subj "/CN=$2" -out "$tmp/$1.csr"
    cat >"$tmp/$1.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=$3
subjectAltName=$san
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EXT
    openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial \
        -CAserial "$tmp/ca.srl" -sha256 -days "$days_leaf" -extfile "$tmp/$1.ext" \
        -out "$out/$1.crt" 2>/dev/null
}
leaf router pts-rig-router serverAuth
leaf client pts-rig-client clientAuth

chmod 0644 "$out"/*.crt
chmod 0600 "$out"/*.key
openssl verify -CAfile "$out/ca.crt" "$out/router.crt" "$out/client.crt" >/dev/null
echo "make-certs: wrote $out/{ca,router,client}.{crt,key}; SAN $san" >&2
