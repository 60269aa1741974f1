#!/usr/bin/env python3
"""Watch a LatentDrive run with the stock zenoh Python API (pip install eclipse-zenoh==1.10.2),
in the manner of zenoh's z_sub / z_get / z_liveliness examples.

  ztool.py sub    [KEY]     subscribe (default latentdrive/**), print each sample
  ztool.py get    KEY       query (e.g. latentdrive/compose/status/**), print each reply
  ztool.py tokens [KEY]     list liveliness tokens (default latentdrive/*/alive/**)

  --connect tcp/127.0.0.1:7447   the router    --user monitor --password ...   credentials
"""
import argparse
import json
import time

import zenoh


def session(args):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if args.user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(args.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(args.password))
    return zenoh.open(conf)


def text(payload, limit=160):
    b = payload.to_bytes()
    try:
        s = b.decode("utf-8")
    except UnicodeDecodeError:
        return f"<{len(b)} bytes binary>"
    return s if len(s) <= limit else s[:limit] + "…"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["sub", "get", "tokens"])
    p.add_argument("key", nargs="?")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--user", default="")
    p.add_argument("--password", default="")
    p.add_argument("--seconds", type=float, default=0, help="sub: stop after this long (0: never)")
    args = p.parse_args()
    with session(args) as s:
        if args.what == "sub":
            key = args.key or "latentdrive/**"
            sub = s.declare_subscriber(
                key, lambda smp: print(f">> [{smp.kind}] {smp.key_expr}: {text(smp.payload)}", flush=True)
            )
            deadline = time.time() + args.seconds if args.seconds else None
            while deadline is None or time.time() < deadline:
                time.sleep(0.1)
            sub.undeclare()
        elif args.what == "get":
            for reply in s.get(args.key or "latentdrive/**", timeout=3.0):
                if reply.ok:
                    print(f">> {reply.ok.key_expr}: {text(reply.ok.payload)}")
        else:
            for reply in s.liveliness().get(args.key or "latentdrive/*/alive/**", timeout=3.0):
                if reply.ok:
                    print(f">> alive: {reply.ok.key_expr}")


if __name__ == "__main__":
    main()
