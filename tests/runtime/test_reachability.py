"""At start the runtime says when its Zenoh settings keep it from the rest of the system: nothing can
reach it, a client with no router, a peer behind a router with gossip off (WARNING); a peer that
only listens says who can reach it (INFO)."""

from __future__ import annotations

import logging

import pytest

from a4d_edge.config import load_config
from a4d_edge.runtime.cli import warn_if_unreachable
from a4d_edge.runtime.config import RuntimeConfig

pytestmark = pytest.mark.lean
ROUTER = '["tcp/127.0.0.1:7447"]'


@pytest.mark.parametrize(("sets", "level", "says"), [
    (["zenoh.listen=[]", "zenoh.connect=[]"], logging.WARNING, "nothing can reach this runtime"),
    (['zenoh.mode="client"', "zenoh.listen=[]", "zenoh.connect=[]", "zenoh.multicast_scouting=false"],
     logging.WARNING, "nothing can reach this runtime"),
    (['zenoh.mode="client"', 'zenoh.listen=["tcp/127.0.0.1:7448"]', "zenoh.connect=[]"], logging.WARNING,
     "a client only talks through a router it connects to"),
    (['zenoh.mode="peer"', f"zenoh.connect={ROUTER}", "zenoh.gossip=false"], logging.WARNING,
     "peers behind that router (a discovery peer, a planner) are never discovered"),
    (['zenoh.listen=["tcp/127.0.0.1:7448"]', "zenoh.connect=[]"], logging.INFO,
     "only sessions that connect to it reach this runtime"),
])
def test_zenoh_settings_that_miss_the_system_are_named_at_start(caplog, sets, level, says):
    caplog.set_level(logging.INFO, logger="a4d_edge.runtime")
    warn_if_unreachable(load_config(RuntimeConfig, None, sets))
    said = [r for r in caplog.records if says in r.getMessage()]
    assert len(said) == 1 and said[0].levelno == level, [r.getMessage() for r in caplog.records]


@pytest.mark.parametrize("sets", [
    [f"zenoh.connect={ROUTER}"],  # a peer on a router, gossip on (the default)
    ['zenoh.mode="client"', f"zenoh.connect={ROUTER}", "zenoh.listen=[]"],
])
def test_settings_that_reach_a_router_say_nothing(caplog, sets):
    caplog.set_level(logging.INFO, logger="a4d_edge.runtime")
    warn_if_unreachable(load_config(RuntimeConfig, None, sets))
    assert not [r.getMessage() for r in caplog.records if r.name.startswith("a4d_edge.runtime")]
