#!/usr/bin/env bash
# Makes the certificates for zenoh's TLS links between LatentDrive's machines: a certificate
# authority (made once, reused after) and, for each name given, a key and a certificate signed
# by it, valid for the host names and addresses listed after the name. Nothing is fetched: it
# runs openssl here. Keys are ECDSA P-256; every certificate serves both ends of a link
# (serverAuth and clientAuth), so one pair per machine does for its router and its roles.
#
#   scripts/make-certs.sh DIR NAME[=HOST,...] [NAME[=HOST,...] ...]
#
#   scripts/make-certs.sh certs router-a=10.0.0.5,gpu-box router-b=10.0.0.6 laptop
#     certs/ca.pem           the authority's certificate: every machine gets it (net.tls_ca)
#     certs/ca.key           its key: keep it off the machines, it signs new certificates
#     certs/router-a.pem     router-a's certificate for 10.0.0.5 and gpu-box (net.tls_certificate)
#     certs/router-a.key     its key (net.tls_private_key), readable by its owner only
#     ...                    laptop's certificate names only `laptop`: enough for a machine that
#                            only connects (a client's name is not checked), not for a listener
#
# A connecting side checks that the listener's certificate names the host or address it dialled
# (`tls/10.0.0.5:7447` needs 10.0.0.5 among router-a's). Valid for DAYS days (default 825).
set -euo pipefail

usage() {
  sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'
  exit "${1:-2}"
}
[ "${1:-}" = "-h" ] || [ "${1:-}" = "--help" ] && usage 0
[ $# -ge 2 ] || { echo "make-certs: give a folder and at least one name" >&2; usage; }
command -v openssl >/dev/null || { echo "make-certs: openssl not found (apt-get install openssl)" >&2; exit 1; }

dir=$1
shift
days=${DAYS:-825}
mkdir -p "$dir"
umask 077

if [ ! -f "$dir/ca.pem" ] || [ ! -f "$dir/ca.key" ]; then
  openssl req -x509 -new -nodes -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 \
    -keyout "$dir/ca.key" -out "$dir/ca.pem" -days "$days" -subj "/CN=LatentDrive CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    2>/dev/null
  echo "make-certs: made the authority $dir/ca.pem"
fi
chmod 644 "$dir/ca.pem"

for spec in "$@"; do
  name=${spec%%=*}
  hosts=$name
  [ "$spec" != "$name" ] && hosts=${spec#*=}
  if ! [[ "$name" =~ ^[A-Za-z0-9][A-Za-z0-9._-]*$ ]]; then
    echo "make-certs: \`$name\` is not a file name (letters, digits, . _ -)" >&2
    exit 2
  fi
  san=""
  IFS=, read -ra list <<<"$hosts"
  for h in "${list[@]}"; do
    [ -n "$h" ] || continue
    if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
  done
  [ -n "$san" ] || { echo "make-certs: \`$spec\` names no host" >&2; exit 2; }
  ext=$(mktemp)
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=${san%,}" >"$ext"
  openssl req -new -nodes -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 \
    -keyout "$dir/$name.key" -out "$dir/$name.csr" -subj "/CN=$name" 2>/dev/null
  openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
    -CAcreateserial -out "$dir/$name.pem" -days "$days" -extfile "$ext" 2>/dev/null
  rm -f "$dir/$name.csr" "$ext"
  chmod 600 "$dir/$name.key"
  chmod 644 "$dir/$name.pem"
  echo "make-certs: $dir/$name.pem for ${san%,}"
done
