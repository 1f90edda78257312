#!/usr/bin/env bash
# Test certificates for comply's Zenoh TLS deployment: one CA, one certificate per router (host)
# and one per service identity. The access-control rules of deploy/zenoh/*/router.json5 match
# the certificates' common names (CN), so the CN of each certificate *is* its role.
#
#   deploy/zenoh/make-test-certs.sh OUT_DIR [HOST=SAN[,SAN...]]... [--client NAME]...
#
#   OUT_DIR   created if missing; gets ca.pem, ca-key.pem, router-<host>.pem/-key.pem for
#             robot, compute and operator, and <name>.pem/-key.pem for every service identity
#   HOST=SAN  extra subjectAltNames of router-<host>, e.g. robot=IP:10.77.0.1,DNS:robot.lab
#             (always present: DNS:comply-<host>, DNS:localhost, IP:127.0.0.1)
#   --client  one more client identity signed by the same CA (tests use a "rogue" one)
#
# These are TEST certificates: EC P-256, valid 30 days, private keys unencrypted. Never commit
# OUT_DIR. For real machines use your own PKI, with the same CNs (see deploy/README.md).
set -euo pipefail

usage() { sed -n '5,13p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }
[[ $# -ge 1 ]] || usage
command -v openssl >/dev/null || { echo "error: openssl not found (apt-get install openssl)" >&2; exit 2; }

out=$1; shift
hosts=(robot compute operator)
clients=(sim controller predictor supervisor recorder)
declare -A extra_san=()
while [[ $# -gt 0 ]]; do
  case $1 in
    --client) [[ $# -ge 2 ]] || usage; clients+=("$2"); shift 2 ;;
    *=*)
      host=${1%%=*}
      case " ${hosts[*]} " in *" $host "*) ;; *)
        echo "error: unknown host '$host' in '$1'; allowed: ${hosts[*]}" >&2; exit 2 ;;
      esac
      extra_san[$host]=${1#*=}; shift ;;
    *) usage ;;
  esac
done

mkdir -p "$out"
cd "$out"
umask 077
days=30

openssl ecparam -name prime256v1 -genkey -noout -out ca-key.pem
openssl req -x509 -new -key ca-key.pem -sha256 -days "$days" -subj "/CN=comply test CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.pem 2>/dev/null

# sign NAME SAN: NAME-key.pem (PKCS#8) and NAME.pem with CN=NAME, for TLS server and client use.
sign() {
  local name=$1 san=$2
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$name-key.pem"
  openssl req -new -key "$name-key.pem" -subj "/CN=$name" -out "$name.csr" 2>/dev/null
  cat > "$name.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
EOF
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -sha256 \
    -days "$days" -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}

for host in "${hosts[@]}"; do
  san="DNS:comply-$host,DNS:localhost,IP:127.0.0.1"
  [[ -n ${extra_san[$host]:-} ]] && san="$san,${extra_san[$host]}"
  sign "router-$host" "$san"
done
for name in "${clients[@]}"; do
  sign "$name" "DNS:$name"
done
rm -f ca.srl
chmod 644 ./*.pem
chmod 600 ./*-key.pem
echo "test certificates in $(pwd): ca.pem, ${hosts[*]/#/router-}, ${clients[*]}"
