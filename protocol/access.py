"""Who may say what in a run: the identities of the swarm and the access rules the router
enforces for them (Zenoh's ``access_control``, default deny).

Identities are Zenoh user names (``transport.auth.usrpwd``)::

    robot-<i>     robot i: publishes only its own output, hears only what is addressed to it
    coordinator   the world and run control: control, sensing, joins, faults
    operator      asks for faults by hand (``swarm fault``), nothing else
    router-<s>    the router of site s (a, b, ...) to the other sites' routers: relays the
                  run's keys; matched by the common name of its certificate (mutual TLS)

Rules, on the keys of :mod:`protocol.keys` (``<run>`` fixed, every other key denied)::

    robot-<i>    put        robot/*/gbp/<i>, robot/<i>/state
                 subscribe  ctl/**, robot/<i>/sense, robot/<i>/gbp/*, liveliness alive/*
                 token      alive/<i>
                 query      ctl/join/<i>
                 receives   ctl/<kind>, robot/<i>/sense, robot/<i>/gbp/*, replies on
                            ctl/join/<i>, alive/* tokens
    coordinator  put        ctl/<kind>, robot/*/sense
                 queryable  ctl/join, ctl/join/*, ctl/fault (and replies there)
                 subscribe  robot/*/state, liveliness alive/*
                 receives   robot/*/state, queries on ctl/join/* and ctl/fault, alive/*
    operator     query      ctl/fault, and receives its replies
    router-<s>   everything on the run's keys, both ways (each router checks its own
                 clients; a message from another site was checked at that site's router)

"receives" are egress rules: the router forwards a message to a session only where the
rule allows it, whatever that session subscribed to. Each identity is also told of the
subscribers and queryables on the keys it puts or queries (egress declarations): a Zenoh
publisher that hears of no subscriber sends nothing. Those declarations carry the
subscriber's own key expression (``robot/*/state``, ``robot/<j>/gbp/*``, ``ctl/**``,
``ctl/join/*``), so the rules name those. A robot cannot put another robot's
batches or state, control, sensing or join replies, cannot subscribe to (or be sent) what
is not addressed to it, and cannot ask for faults. The anonymous join key ``ctl/join`` (the
coordinator assigns the id) is nobody's under these rules: it serves only runs without
authentication (``--insecure``).
"""

from __future__ import annotations

import re
from typing import Any

from protocol import keys

COORDINATOR = "coordinator"
OPERATOR = "operator"
_ROBOT_RE = re.compile(r"robot-(0|[1-9][0-9]*)")
_SITES = "abcdefghijklmnopqrstuvwxyz"

#: Zenoh's message kinds, as its ACL names them.
_PUT = ["put", "delete"]
_SUB = ["declare_subscriber"]
_QUERYABLE = ["declare_queryable"]
_LIVE_SUB = ["declare_liveliness_subscriber", "liveliness_query"]
_EVERY = [*_PUT, *_SUB, *_QUERYABLE, "query", "reply", "liveliness_token", *_LIVE_SUB]


def robot_user(rid: int) -> str:
    """Robot ``rid``'s user name."""
    return f"robot-{keys.validate_robot_id(rid)}"


def router_user(site: int) -> str:
    """The identity (certificate common name) of site ``site``'s router: router-a, -b, ..."""
    if not 0 <= site < len(_SITES):
        raise ValueError(f"site: must be 0..{len(_SITES) - 1}, got {site!r}")
    return f"router-{_SITES[site]}"


def robot_of_user(user: str) -> int | None:
    """The robot id of a robot's user name; None for any other name."""
    m = _ROBOT_RE.fullmatch(user)
    return int(m.group(1)) if m else None


def _rule(rid: str, messages: list[str], key_exprs: list[str], flow: str) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": key_exprs,
    }


def _ctl(run: str) -> list[str]:
    return [keys.ctl_key(run, k) for k in keys.CTL_KINDS]


def _all_inboxes(run: str) -> str:
    return keys.gbp_inbox(run, 0).replace("/robot/0/", "/robot/*/")


def robot_rules(run: str, rid: int) -> list[dict[str, Any]]:
    """Robot ``rid``'s rules (the module's table)."""
    tag = f"robot-{rid}"
    inbox, sense, state = (
        keys.gbp_inbox(run, rid),
        keys.sense_key(run, rid),
        keys.state_key(run, rid),
    )
    own_batches = keys.gbp_outbox(run, rid)
    join = keys.join_key(run, rid)
    return [
        _rule(f"{tag}-put", _PUT, [own_batches, state], "ingress"),
        _rule(f"{tag}-sub", _SUB, [keys.ctl_wildcard(run), sense, inbox], "ingress"),
        _rule(f"{tag}-live-sub", _LIVE_SUB, [keys.alive_wildcard(run)], "ingress"),
        _rule(f"{tag}-token", ["liveliness_token"], [keys.alive_key(run, rid)], "ingress"),
        _rule(f"{tag}-join", ["query"], [join], "ingress"),
        _rule(f"{tag}-recv", _PUT, [*_ctl(run), sense, inbox], "egress"),
        _rule(f"{tag}-recv-join", ["reply"], [join], "egress"),
        _rule(f"{tag}-recv-live", ["liveliness_token"], [keys.alive_wildcard(run)], "egress"),
        _rule(f"{tag}-see-subs", _SUB, [_all_inboxes(run), keys.state_wildcard(run)], "egress"),
        _rule(f"{tag}-see-join", _QUERYABLE, [keys.join_wildcard(run)], "egress"),
    ]


def coordinator_rules(run: str) -> list[dict[str, Any]]:
    """The coordinator's rules (where it is a client of a router of its own)."""
    sense_all = keys.sense_wildcard(run)
    queryables = [keys.join_key(run), keys.join_wildcard(run), keys.fault_key(run)]
    return [
        _rule("coordinator-put", _PUT, [*_ctl(run), sense_all], "ingress"),
        _rule("coordinator-queryable", [*_QUERYABLE, "reply"], queryables, "ingress"),
        _rule("coordinator-sub", _SUB, [keys.state_wildcard(run)], "ingress"),
        _rule("coordinator-live-sub", _LIVE_SUB, [keys.alive_wildcard(run)], "ingress"),
        _rule("coordinator-recv", _PUT, [keys.state_wildcard(run)], "egress"),
        _rule("coordinator-recv-query", ["query"], queryables, "egress"),
        _rule("coordinator-recv-live", ["liveliness_token"], [keys.alive_wildcard(run)], "egress"),
        _rule("coordinator-see-subs", _SUB, [keys.ctl_wildcard(run), sense_all], "egress"),
    ]


def operator_rules(run: str) -> list[dict[str, Any]]:
    """The operator's rules: ask for faults, hear the answer."""
    return [
        _rule("operator-fault", ["query"], [keys.fault_key(run)], "ingress"),
        _rule("operator-recv", ["reply"], [keys.fault_key(run)], "egress"),
        _rule("operator-see-fault", _QUERYABLE, [keys.fault_key(run)], "egress"),
    ]


def router_rules(run: str, router: str) -> list[dict[str, Any]]:
    """A site router's rules at another site's router: relay every message of the run."""
    return [
        _rule(f"{router}-relay-in", _EVERY, [keys.run_wildcard(run)], "ingress"),
        _rule(f"{router}-relay-out", _EVERY, [keys.run_wildcard(run)], "egress"),
    ]


def access_control(run: str, n_robots: int, sites: int = 1) -> dict[str, Any]:
    """Zenoh's ``access_control`` block for a run of ``n_robots`` over ``sites`` routers:
    default deny, one subject and one policy per identity (the same block at every
    router: a router's own subject never matches at itself)."""
    keys.validate_run(run)
    if n_robots < 1:
        raise ValueError(f"n_robots: must be at least 1, got {n_robots}")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    if sites < 1:
        raise ValueError(f"sites: must be at least 1, got {sites}")

    def add(user: str, its_rules: list[dict[str, Any]], by: str = "usernames") -> None:
        rules.extend(its_rules)
        subjects.append({"id": user, by: [user]})
        policies.append({"id": user, "rules": [r["id"] for r in its_rules], "subjects": [user]})

    add(COORDINATOR, coordinator_rules(run))
    add(OPERATOR, operator_rules(run))
    for rid in range(n_robots):
        add(robot_user(rid), robot_rules(run, rid))
    if sites > 1:
        for site in range(sites):
            name = router_user(site)
            add(name, router_rules(run, name), by="cert_common_names")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
