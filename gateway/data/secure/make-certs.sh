#!/usr/bin/env sh
# Write a test PKI for the secure Zenoh field setup (docs/zenoh-field-setup.md) into a folder:
#   ca.pem / ca-key.pem                 the field's certificate authority
#   router.pem / router-key.pem         the router on the field laptop (SAN localhost, 127.0.0.1)
#   gateway.pem, ugv1.pem, ugv2.pem ... client certificates for mutual TLS (+ *-key.pem)
#   monitor.pem                         the monitoring client's (`fieldgw status`), always
#   rogue-ca.pem, rogue.pem             a certificate from ANOTHER CA (for refusal tests)
# Usage: make-certs.sh OUT_DIR [NAME ...]     (default names: gateway ugv1 ugv2 ugv3)
# Test material only: keys are unencrypted, validity 30 days. Needs openssl (1.1.1 or 3.x).
set -eu
out=${1:?usage: make-certs.sh OUT_DIR [NAME ...]}
shift
[ "$#" -gt 0 ] || set -- gateway ugv1 ugv2 ugv3
mkdir -p "$out"
cd "$out"
days=30
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
ca() {  # ca NAME CN
  key "$1-key.pem"
  openssl req -x509 -new -key "$1-key.pem" -sha256 -days $days -subj "/CN=$2" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$1.pem" 2>/dev/null
}
leaf() {  # leaf NAME CA SAN EKU
  key "$1-key.pem"
  openssl req -new -key "$1-key.pem" -subj "/CN=$1" -out "$1.csr" 2>/dev/null
  printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=%s\nsubjectAltName=%s\n' \
    "$4" "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA "$2.pem" -CAkey "$2-key.pem" -CAcreateserial -sha256 \
    -days $days -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
ca ca "fieldgw test CA"
leaf router ca "DNS:localhost,IP:127.0.0.1" "serverAuth,clientAuth"
for n in "$@" monitor; do leaf "$n" ca "DNS:$n" "clientAuth,serverAuth"; done
ca rogue-ca "some other CA"
leaf rogue rogue-ca "DNS:rogue" "clientAuth,serverAuth"
rm -f ./*.srl
echo "wrote CA, router, $*, monitor, rogue into $(pwd)"
