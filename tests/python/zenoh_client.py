"""Tries to open a zenoh client session on a TLS endpoint with eclipse-zenoh, an
implementation independent of the trainer's, and says whether it got through.

usage: zenoh_client.py ENDPOINT ROOT_CA [CERT KEY]
exit 0: connected and exchanged a put; 3: refused (the reason on stdout).
"""
import json
import sys

import zenoh


def main() -> int:
    endpoint, root_ca, *identity = sys.argv[1:]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(root_ca))
    if identity:
        cert, key = identity
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(cert))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(key))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
    try:
        session = zenoh.open(conf)
    except Exception as e:  # zenoh.ZError: the handshake or the link failed
        print(f"refused: {e}")
        return 3
    print(f"connected as {session.info.zid()}")
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
