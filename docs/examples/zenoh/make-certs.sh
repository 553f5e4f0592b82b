#!/bin/sh
# A throwaway CA and one certificate per process for the mTLS + access-control recipe
# (docs/DEPLOY.md). The access control reads each client's identity from its
# certificate's common name: vehicle, companion, gcs.
#   sh make-certs.sh DIR [ROUTER_HOST]   (ROUTER_HOST: the router's DNS name, default localhost)
# Extra names (e.g. an "intruder" signed by the same CA, for a test): EXTRA="intruder".
set -eu
dir=${1:?usage: make-certs.sh DIR [ROUTER_HOST]}
host=${2:-localhost}
mkdir -p "$dir"
cd "$dir"
days=${DAYS:-30}
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
  -subj "/CN=vtrack test CA" -keyout ca.key -out ca.crt 2>/dev/null
leaf() {  # name, extensions
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$1" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf '%s\n' "$2" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -days "$days" \
    -extfile "$1.ext" -out "$1.crt" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
leaf router "basicConstraints=CA:FALSE
keyUsage=digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=DNS:$host,DNS:localhost,IP:127.0.0.1"
for n in vehicle companion gcs ${EXTRA:-}; do
  leaf "$n" "basicConstraints=CA:FALSE
keyUsage=digitalSignature
extendedKeyUsage=clientAuth"
done
chmod 600 ./*.key
echo "certificates in $dir: ca.crt router.crt vehicle.crt companion.crt gcs.crt ${EXTRA:-}"
