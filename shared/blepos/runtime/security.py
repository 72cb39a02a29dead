"""Access control for a blepos deployment: who may publish and subscribe what.

One Zenoh router enforces it (Zenoh 1.x access control with user/password
authentication; a client with a wrong or no password cannot even connect).
Every role below is a Zenoh user; everything not allowed is denied:

=============  ==========================================================
role           may
=============  ==========================================================
gateway        put ``scan/**``, ``truth/**`` (phones, robots, BLE gateways; replay, mark)
ingest         subscribe ``scan/**``; put ``obs/**``, ``errors/ingest``
classifier     subscribe ``obs/**``, ``calib/**``; put ``los/**``,
               ``model/**``, ``errors/classifier``; answer ``model/**``
localizer      subscribe ``los/**``, ``obs/**``, ``model/**``; put
               ``pose/**``, ``health/**``, ``selfcal/**``, ``errors/localizer``;
               ask ``model/**``
dashboard      subscribe ``pose/**``, ``truth/**``, ``model/**``, ``errors/**``,
               ``health/**``, ``selfcal/**``; read the liveliness tokens and the services' ``stats``
homeassistant  subscribe ``pose/**``; put ``errors/homeassistant`` (the MQTT bridge)
ops            subscribe and ask everything, publish nothing (`blepos tail`)
=============  ==========================================================

Each service also holds its liveliness token ``alive/{service}/*`` and
answers ``stats/{service}/*``; localizers watch each other's tokens (to
share targets) and the classifiers' (to subscribe ``obs/**`` while none is
alive). Keys are ``{prefix}/*/{kind}/...``: one ACL serves every site.

`blepos credentials --out DIR` writes a random password per role: the
router's dictionary (``credentials.txt``), the router config with the ACL
(``router.json5``) and one client config per role (``client-{role}.json5``),
all readable by the owner only. Nothing secret is in the repository.
"""

from __future__ import annotations

import argparse
from blepos.runtime.helpfmt import RawDefaultsHelpFormatter
import json
import os
import secrets
import sys
from pathlib import Path

__all__ = ["ROLES", "acl_rules", "main", "router_config", "write_credentials"]

ROLES = ("gateway", "ingest", "classifier", "localizer", "dashboard", "homeassistant", "ops")

# messages a client sends (ingress at the router) and receives (egress)
_SUB = "declare_subscriber"


def _rule(rid: str, flows: list[str], messages: list[str], kinds: list[str], prefix: str) -> dict:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages,
            "key_exprs": [f"{prefix}/*/{k}" for k in kinds]}


def _role_rules(role: str, prefix: str) -> list[dict]:
    """Allow rules of one role: what it may send (ingress) and receive (egress)."""
    def publish(*kinds):
        # the publisher must also *see* the matching subscribers: Zenoh 1.x clients filter their
        # puts by the subscriber declarations the router sends them (without it, only the puts
        # made before that filter was set up get through)
        return [_rule(f"{role}-put", ["ingress"], ["put"], list(kinds), prefix),
                _rule(f"{role}-subs-in", ["egress"], [_SUB], list(kinds), prefix)]

    def subscribe(*kinds):
        return [_rule(f"{role}-sub", ["ingress"], [_SUB], list(kinds), prefix),
                _rule(f"{role}-recv", ["egress"], ["put"], list(kinds), prefix)]

    def answer(*kinds):  # a queryable: declare it, receive queries, send replies
        return [_rule(f"{role}-qbl", ["ingress"], ["declare_queryable", "reply"], list(kinds), prefix),
                _rule(f"{role}-qry-in", ["egress"], ["query"], list(kinds), prefix)]

    def ask(*kinds):  # queries: send them, see the queryables, receive the replies
        return [_rule(f"{role}-ask", ["ingress"], ["query"], list(kinds), prefix),
                _rule(f"{role}-reply-in", ["egress"], ["reply", "declare_queryable"], list(kinds), prefix)]

    def alive(service):
        return [_rule(f"{role}-alive", ["ingress"], ["liveliness_token"], [f"alive/{service}/*"], prefix),
                *answer(f"stats/{service}/*")]

    def watch_alive(*patterns):
        return [_rule(f"{role}-watch", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"],
                      list(patterns), prefix),
                _rule(f"{role}-watch-in", ["egress"], ["liveliness_token", "reply"], list(patterns), prefix)]

    if role == "gateway":
        return publish("scan/**", "truth/**")
    if role == "ingest":
        return [*subscribe("scan/**"), *publish("obs/**", "errors/ingest"), *alive("ingest")]
    if role == "classifier":
        return [*subscribe("obs/**", "calib/**"), *publish("los/**", "model/**", "errors/classifier"),
                *answer("model/**"), *alive("classifier")]
    if role == "localizer":
        return [*subscribe("los/**", "obs/**", "model/**"), *publish("pose/**", "health/**", "selfcal/**", "errors/localizer"),
                *ask("model/**"), *alive("localizer"),
                *watch_alive("alive/localizer/*", "alive/classifier/*")]
    if role == "dashboard":
        return [*subscribe("pose/**", "truth/**", "model/**", "errors/**", "health/**", "selfcal/**"), *ask("model/**", "stats/**"),
                *watch_alive("alive/**"), *alive("dashboard")]
    if role == "homeassistant":
        return [*subscribe("pose/**"), *publish("errors/homeassistant"), *alive("homeassistant")]
    if role == "ops":
        return [*subscribe("**"), *ask("**"), *watch_alive("alive/**")]
    raise ValueError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")


def acl_rules(prefix: str = "blepos", roles=ROLES) -> dict:
    """The ``access_control`` section: default deny, one subject (Zenoh user) and policy per role."""
    rules, policies = [], []
    for role in roles:
        rr = _role_rules(role, prefix)
        for k, r in enumerate(rr):
            r["id"] = f"{r['id']}-{k}"
        rules += rr
        policies.append({"id": f"policy-{role}", "rules": [r["id"] for r in rr], "subjects": [f"role-{role}"]})
    subjects = [{"id": f"role-{role}", "usernames": [role]} for role in roles]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(dictionary_file: str | Path, prefix: str = "blepos", roles=ROLES) -> dict:
    """A router config: user/password authentication against ``dictionary_file`` plus the ACL."""
    return {"mode": "router",
            "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}},
            "access_control": acl_rules(prefix, roles)}


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def write_credentials(out_dir: str | Path, prefix: str = "blepos", roles=ROLES,
                      dictionary_path: str | None = None) -> dict[str, Path]:
    """Random passwords for ``roles``; writes credentials.txt, router.json5 and client-{role}.json5.

    dictionary_path: where the router will find credentials.txt (default: its
    path here; in a container, where the file is mounted). Returns the paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    passwords = {role: secrets.token_urlsafe(24) for role in roles}
    paths = {"credentials": out / "credentials.txt", "router": out / "router.json5"}
    _write_private(paths["credentials"], "".join(f"{r}:{p}\n" for r, p in passwords.items()))
    cfg = router_config(dictionary_path or paths["credentials"].resolve(), prefix, roles)
    _write_private(paths["router"], json.dumps(cfg, indent=2) + "\n")
    for role, pw in passwords.items():
        p = paths[f"client-{role}"] = out / f"client-{role}.json5"
        _write_private(p, json.dumps({"transport": {"auth": {"usrpwd": {"user": role, "password": pw}}}},
                                     indent=2) + "\n")
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="blepos credentials", description=__doc__,
                                formatter_class=RawDefaultsHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="directory for the generated files (keep it private)")
    p.add_argument("--prefix", default="blepos", help="key prefix of the deployment")
    p.add_argument("--roles", nargs="+", default=list(ROLES), choices=ROLES, help="roles to create")
    p.add_argument("--dictionary-path", help="path of credentials.txt as the router will see it "
                                             "(e.g. /etc/zenoh/secrets/credentials.txt in a container)")
    args = p.parse_args(argv)
    paths = write_credentials(args.out, args.prefix, args.roles, args.dictionary_path)
    print(f"wrote {len(paths)} files to {args.out} (mode 600):", file=sys.stderr)
    for name, path in paths.items():
        print(f"  {name:18s} {path}", file=sys.stderr)
    print("router:   blepos router --zenoh-config DIR/router.json5 --listen tcp/0.0.0.0:7447\n"
          "services: blepos ingest --zenoh-config DIR/client-ingest.json5 ... (one file per role)",
          file=sys.stderr)
    return 0
