#!/usr/bin/env bash
# Make a test certificate authority and a router certificate signed by it, for Zenoh over TLS.
#
#   deploy/tls/make-certs.sh [OUT_DIR] [SAN ...]
#
# OUT_DIR (default deploy/tls/certs) receives ca.pem, ca-key.pem, router.pem, router-key.pem.
# The router certificate always names localhost and 127.0.0.1; add the names and addresses the
# clients use to reach the router as extra SANs, e.g.
#
#   deploy/tls/make-certs.sh deploy/tls/certs DNS:router.lab.example IP:10.0.0.1
#
# Clients verify the router against ca.pem (deploy/tls/client-tls.json5): copy ca.pem to every
# client host; router-key.pem and ca-key.pem stay on the router host / offline.
# These are test certificates (self-made CA, 825 days); use your own PKI for production.
set -euo pipefail

out="${1:-deploy/tls/certs}"
shift || true
san="DNS:localhost,IP:127.0.0.1"
for extra in "$@"; do
    san="$san,$extra"
done

command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$out"
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# ECDSA P-256 keys in PKCS#8 PEM: what rustls (Zenoh's TLS) reads.
openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca-key.pem"
openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days 825 -subj "/CN=d2sr test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"

openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/router-key.pem"
openssl req -new -key "$out/router-key.pem" -subj "/CN=d2sr-router" -out "$tmp/router.csr"
cat >"$tmp/ext.cnf" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth
subjectAltName=$san
EOF
openssl x509 -req -in "$tmp/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -days 825 -sha256 -extfile "$tmp/ext.cnf" -out "$out/router.pem"

chmod 644 "$out/ca.pem" "$out/router.pem"
echo "wrote $out/{ca.pem,ca-key.pem,router.pem,router-key.pem} (router SAN: $san)"
