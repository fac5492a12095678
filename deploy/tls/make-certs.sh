#!/usr/bin/env bash
# Make a test certificate authority and one certificate per identity, with openssl.
#
#   deploy/tls/make-certs.sh OUT_DIR [--router-san SAN] [--days N] [IDENTITY...]
#
# OUT_DIR/ca.crt                 the CA every machine trusts (root_ca_certificate)
# OUT_DIR/<identity>.crt / .key  one certificate and private key per identity; the certificate's
#                                common name (CN) is the identity the router's access control
#                                matches (cert_common_names), so it must be the service's name
#
# IDENTITY defaults to the services of deploy/or/ plus "operator" (the person or console that may
# enable or stop the arm). The "router" certificate is the router's server certificate: clients
# check its subject alternative names against the endpoint they dial (verify_name_on_connect), so
# --router-san must list the vision PC's host name and/or address, e.g.
#   --router-san DNS:vision-pc,IP:192.168.10.2
# (default DNS:vision-pc,DNS:localhost,IP:127.0.0.1). DNS:localhost and IP:127.0.0.1 are always added:
# the vision PC's own services dial the router on tls/localhost:7447.
#
# Expiry: identity number k (in the order given) gets --days minus 7*k days, so no two certificates
# expire on the same day (zenoh closes a link when its certificate expires: close_link_on_expiration)
# and renewals come one at a time; `irisnav status` warns 30 days ahead.
#
# The CA key (OUT_DIR/ca.key) signs new certificates: keep it off the OR machines. An existing
# CA in OUT_DIR is reused, so running the script again with a new IDENTITY adds one certificate.
# This is a TEST CA. For a clinical installation use a CA dedicated to this robot cell (not a
# hospital-wide one: any certificate with CN=operator from a trusted CA may enable the arm).
set -euo pipefail

usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }

[[ $# -ge 1 ]] || usage 2
case "$1" in -h|--help) usage 0 ;; esac
out=$1; shift
router_san="DNS:vision-pc,DNS:localhost,IP:127.0.0.1"
days=825
ids=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --router-san) router_san=$2; shift 2 ;;
    --days) days=$2; shift 2 ;;
    -h|--help) usage 0 ;;
    -*) echo "make-certs.sh: unknown option $1" >&2; usage 2 ;;
    *) ids+=("$1"); shift ;;
  esac
done
[[ ${#ids[@]} -gt 0 ]] || ids=(router capture detect fit pose recorder arm operator)
[[ $router_san == *DNS:localhost* ]] || router_san="$router_san,DNS:localhost"
[[ $router_san == *IP:127.0.0.1* ]] || router_san="$router_san,IP:127.0.0.1"
command -v openssl >/dev/null || { echo "make-certs.sh: openssl is not installed (apt-get install openssl)" >&2; exit 2; }

mkdir -p "$out"
umask 077
if [[ ! -f "$out/ca.key" || ! -f "$out/ca.crt" ]]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca.key"
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/O=irisnav/CN=irisnav test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.crt" 2>/dev/null
fi

k=0
for id in "${ids[@]}"; do
  id_days=$(( days - 7 * k > 1 ? days - 7 * k : 1 )); k=$((k + 1))
  [[ $id =~ ^[A-Za-z0-9_-]+$ ]] || { echo "make-certs.sh: identity '$id' may only contain letters, digits, _ and -" >&2; exit 2; }
  ext=$(mktemp)
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature"
    if [[ $id == router ]]; then
      echo "extendedKeyUsage=serverAuth,clientAuth"
      echo "subjectAltName=$router_san"
    else
      echo "extendedKeyUsage=clientAuth,serverAuth"
      echo "subjectAltName=DNS:$id"
    fi
  } >"$ext"
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$id.key"
  openssl req -new -key "$out/$id.key" -subj "/O=irisnav/CN=$id" -out "$out/$id.csr" 2>/dev/null
  openssl x509 -req -in "$out/$id.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial -sha256 \
    -days "$id_days" -extfile "$ext" -out "$out/$id.crt" 2>/dev/null
  rm -f "$out/$id.csr" "$ext"
done
chmod 644 "$out"/*.crt
echo "certificates in $out: ca.crt $(printf '%s.crt ' "${ids[@]}")"
