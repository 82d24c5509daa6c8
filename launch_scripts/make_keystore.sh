#!/usr/bin/env bash
# Makes an SROS2 keystore (DDS Security) for the lkmrl node suite with
# openssl only: an identity CA and a permissions CA, the signed domain
# governance (discovery, liveliness and every topic protected, payloads
# encrypted) and one enclave per node and tool with its certificate, private
# key and signed least-privilege permissions. docs/security.md explains the
# model, the files and key rotation.
#
# Usage: launch_scripts/make_keystore.sh [options] KEYSTORE
#   --namespace NS         the nodes' namespace (default /lkmrl)
#   --enclave NAME         (re)issue only this enclave (repeatable); default:
#                          every enclave below. Existing CAs are kept.
#   --days N               validity of enclave certificates and permissions (default 365)
#   --valid-from UTC       validity start instead of now, YYYY-MM-DDTHH:MM:SS
#   --valid-until UTC      validity end instead of --days, YYYY-MM-DDTHH:MM:SS
#   --ca-days N            validity of new CAs (default 3650)
#   --new-cas              replace both CAs (invalidates every enclave: reissue all)
#   --bench-tools          also the enclave of `lkmrl-bag play`, which publishes
#                          commands: for test benches, never on a vehicle
#   --list                 print the enclave names and their topics, then exit
#
# Enclaves (under the namespace NS, default /lkmrl):
#   NS/simulator   publishes observation, scene, episode_status; reads commands,
#                  beliefs and /diagnostics (the demo prints peers' reports)
#   NS/inference   publishes pedestrian_belief(s); reads observation, scene
#   NS/policy      publishes control_command (the only one) and markers; reads observation,
#                  scene, pedestrian_belief(s)
#   NS/bridge      the vehicle bridge: the simulator's rights
#   NS/bag_record  `lkmrl-bag record`: reads the suite's topics, publishes none
#   NS/bag_play    `lkmrl-bag play` (--bench-tools only): publishes the suite's topics
# Every node also publishes /rosout, /diagnostics, /parameter_events and its
# parameter (and lifecycle) service replies and events, and reads its service
# requests; every participant reads and writes ros_discovery_info.
set -euo pipefail

usage() { sed -n '2,32p' "$0" | sed 's/^# \{0,1\}//'; }

ns=/lkmrl
days=365
ca_days=3650
valid_from=""
valid_until=""
new_cas=0
bench_tools=0
list=0
only=()
ks=""
while [[ $# -gt 0 ]]; do
    case "$1" in
        --namespace) ns="$2"; shift 2 ;;
        --enclave) only+=("$2"); shift 2 ;;
        --days) days="$2"; shift 2 ;;
        --valid-from) valid_from="$2"; shift 2 ;;
        --valid-until) valid_until="$2"; shift 2 ;;
        --ca-days) ca_days="$2"; shift 2 ;;
        --new-cas) new_cas=1; shift ;;
        --bench-tools) bench_tools=1; shift ;;
        --list) list=1; shift ;;
        -h|--help) usage; exit 0 ;;
        -*) echo "make_keystore.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
        *) [[ -z "$ks" ]] || { echo "make_keystore.sh: one KEYSTORE only" >&2; exit 2; }
           ks="$1"; shift ;;
    esac
done
ns="/$(echo "$ns" | sed 's#^/*##; s#/*$##')"
[[ "$ns" =~ ^/[A-Za-z0-9_/]*$ ]] || { echo "make_keystore.sh: bad namespace $ns" >&2; exit 2; }
[[ "$days" =~ ^[0-9]+$ && "$ca_days" =~ ^[0-9]+$ ]] || { echo "make_keystore.sh: --days/--ca-days take a number" >&2; exit 2; }
command -v openssl >/dev/null || { echo "make_keystore.sh: openssl not found (Debian package openssl)" >&2; exit 1; }
t="${ns#/}"          # namespace as it appears in DDS topic names: rt/<t>/...
[[ -n "$t" ]] && t="$t/"

# ------------------------------------------------------------ permissions
# DDS topic names: ROS topic /a/b is rt/a/b, a service /n/s has the request
# topic rq/n/sRequest and the reply topic rr/n/sReply (rmw_dds_common).
# Patterns are fnmatch-style, as the DDS Security permissions schema says.

# node_common FQN: what every ROS node of ours needs besides its own topics.
node_common_pub() { echo "ros_discovery_info rt/rosout rt/diagnostics rt/parameter_events rr$1/*Reply"; }
node_common_sub() { echo "ros_discovery_info rt/clock rq$1/*Request"; }

enclaves=("${ns}/simulator" "${ns}/inference" "${ns}/policy" "${ns}/bridge" "${ns}/bag_record")
[[ $bench_tools == 1 ]] && enclaves+=("${ns}/bag_play")

# Sets pub and sub (space-separated DDS topic patterns) for enclave $1.
topics_of() {
    local e="$1" node
    case "$e" in
        "${ns}/simulator"|"${ns}/bridge")
            node="${ns%/}/${e##*/}"
            pub="rt/${t}observation rt/${t}scene rt/${t}episode_status $(node_common_pub "$node")"
            sub="rt/${t}control_command rt/${t}pedestrian_belief rt/${t}pedestrian_beliefs rt/diagnostics $(node_common_sub "$node")" ;;
        "${ns}/inference")
            node="${ns%/}/inference"
            pub="rt/${t}pedestrian_belief rt/${t}pedestrian_beliefs rt${node}/transition_event $(node_common_pub "$node")"
            sub="rt/${t}observation rt/${t}scene $(node_common_sub "$node")" ;;
        "${ns}/policy")
            node="${ns%/}/policy"
            pub="rt/${t}control_command rt/${t}markers rt${node}/transition_event $(node_common_pub "$node")"
            sub="rt/${t}observation rt/${t}scene rt/${t}pedestrian_belief rt/${t}pedestrian_beliefs $(node_common_sub "$node")" ;;
        "${ns}/bag_record")
            # The recorder's node is /lkmrl_bag_recorder (bags/tool/src/record.rs).
            pub="ros_discovery_info rt/parameter_events rr/lkmrl_bag_recorder/*Reply"
            sub="rt/${t}* rt/diagnostics ros_discovery_info rt/clock rq/lkmrl_bag_recorder/*Request" ;;
        "${ns}/bag_play")
            pub="rt/${t}* ros_discovery_info rt/parameter_events rr/lkmrl_bag_player/*Reply"
            sub="ros_discovery_info rt/clock rq/lkmrl_bag_player/*Request" ;;
        *) echo "make_keystore.sh: unknown enclave $e (known: ${enclaves[*]})" >&2; exit 2 ;;
    esac
}

if [[ $list == 1 ]]; then
    for e in "${enclaves[@]}"; do
        topics_of "$e"
        printf '%s\n  publish:   %s\n  subscribe: %s\n' "$e" "$pub" "$sub"
    done
    exit 0
fi
[[ -n "$ks" ]] || { usage >&2; exit 2; }
if [[ ${#only[@]} -gt 0 ]]; then
    for e in "${only[@]}"; do topics_of "$e"; done  # refuses unknown names
    enclaves=("${only[@]}")
fi

# ------------------------------------------------------------ dates
# X.509 wants YYYYMMDDHHMMSSZ, the permissions XML YYYY-MM-DDTHH:MM:SS (UTC).
epoch() { date -u -d "$1" +%s; }
utc() { date -u -d "@$1" +%Y-%m-%dT%H:%M:%S; }
x509_date() { date -u -d "@$1" +%Y%m%d%H%M%SZ; }
from_s=$(epoch "${valid_from:-now}")
if [[ -n "$valid_until" ]]; then until_s=$(epoch "$valid_until"); else until_s=$((from_s + days * 86400)); fi
((until_s > from_s)) || { echo "make_keystore.sh: the validity ends before it starts" >&2; exit 2; }
from=$(utc "$from_s")
until=$(utc "$until_s")

# ------------------------------------------------------------ CAs
mkdir -p "$ks/public" "$ks/private" "$ks/enclaves"
chmod 700 "$ks/private"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

# make_ca NAME "Common Name": a self-signed EC P-256 CA (ECDSA-SHA256, the
# algorithms of DDS:Auth:PKI-DH and DDS:Access:Permissions).
make_ca() {
    local name="$1" cn="$2"
    if [[ $new_cas == 0 && -f "$ks/public/$name.cert.pem" && -f "$ks/private/$name.key.pem" ]]; then
        return
    fi
    (umask 077; openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$ks/private/$name.key.pem")
    openssl req -x509 -new -sha256 -key "$ks/private/$name.key.pem" -out "$ks/public/$name.cert.pem" \
        -days "$ca_days" -subj "/CN=$cn" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign,digitalSignature" 2>/dev/null
    echo "made $name: $ks/public/$name.cert.pem"
}
make_ca identity_ca "lkmrl identity CA"
make_ca permissions_ca "lkmrl permissions CA"

# sign_doc XML P7S: S/MIME (multipart/signed, text) by the permissions CA,
# the format of the DDS Security specification and SROS2.
sign_doc() {
    openssl smime -sign -text -md sha256 -in "$1" -out "$2" \
        -signer "$ks/public/permissions_ca.cert.pem" -inkey "$ks/private/permissions_ca.key.pem"
}

# ------------------------------------------------------------ governance
gov="$ks/enclaves/governance.xml"
cat >"$gov" <<'XML'
<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
      <domains>
        <id_range>
          <min>0</min>
          <max>232</max>
        </id_range>
      </domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
      <rtps_protection_kind>SIGN</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>ENCRYPT</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
XML
sign_doc "$gov" "$ks/enclaves/governance.p7s"

# ------------------------------------------------------------ enclaves
topic_list() {
    local p
    for p in $1; do printf '            <topic>%s</topic>\n' "$p"; done
}

# issue_cert NAME DIR: key + CSR + certificate signed by the identity CA,
# valid from $from until $until (`openssl ca` is the one openssl command
# that takes both dates).
issue_cert() {
    local name="$1" dir="$2" cfg="$tmp/ca.cnf"
    : >"$tmp/index.txt"
    echo 01 >"$tmp/serial"   # unused: -rand_serial, but openssl ca wants the entry
    cat >"$cfg" <<CNF
[ ca ]
default_ca = identity
[ identity ]
database = $tmp/index.txt
serial = $tmp/serial
new_certs_dir = $tmp
default_md = sha256
policy = any_name
unique_subject = no
x509_extensions = enclave
[ any_name ]
commonName = supplied
[ enclave ]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature,keyAgreement
[ req ]
distinguished_name = dn
prompt = no
[ dn ]
CN = $name
CNF
    (umask 077; openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/key.pem")
    openssl req -new -config "$cfg" -key "$dir/key.pem" -out "$tmp/req.csr"
    openssl ca -batch -notext -rand_serial -config "$cfg" -in "$tmp/req.csr" -out "$dir/cert.pem" \
        -cert "$ks/public/identity_ca.cert.pem" -keyfile "$ks/private/identity_ca.key.pem" \
        -startdate "$(x509_date "$from_s")" -enddate "$(x509_date "$until_s")" 2>"$tmp/ca.log" \
        || { cat "$tmp/ca.log" >&2; exit 1; }
}

for e in "${enclaves[@]}"; do
    topics_of "$e"
    dir="$ks/enclaves${e}"
    mkdir -p "$dir"
    issue_cert "$e" "$dir"
    cat >"$dir/permissions.xml" <<XML
<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="$e">
      <subject_name>CN=$e</subject_name>
      <validity>
        <not_before>$from</not_before>
        <not_after>$until</not_after>
      </validity>
      <allow_rule>
        <domains>
          <id_range>
            <min>0</min>
            <max>232</max>
          </id_range>
        </domains>
        <publish>
          <topics>
$(topic_list "$pub")
          </topics>
        </publish>
        <subscribe>
          <topics>
$(topic_list "$sub")
          </topics>
        </subscribe>
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
XML
    sign_doc "$dir/permissions.xml" "$dir/permissions.p7s"
    # The CA certificates and the governance are shared: relative links, as
    # SROS2 makes them, so a new CA or governance reaches every enclave.
    for f in identity_ca.cert.pem permissions_ca.cert.pem; do
        ln -sfr "$ks/public/$f" "$dir/$f"
    done
    ln -sfr "$ks/enclaves/governance.p7s" "$dir/governance.p7s"
    echo "enclave $e: $dir (valid $from .. $until UTC)"
done
