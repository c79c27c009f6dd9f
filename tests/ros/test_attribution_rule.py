"""The decision node's relevance rule (issue 25) and residual (issue 23 item 4) over real processes: with
``-p attribution:=lrp-ref`` the latched policy names the rule and its reference, the rows sum to Q − Q(x₀)
and an absent vehicle gets no relevance; under either rule relevance + residual = Q per action."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import ObservationCodec, decode_json, per_action_codec, relevance_codec

FAST = {"road_engine": "fast", "duration": 4, "vehicles_count": 15}


def _run(ns: str, rule: str) -> dict:
    with AgrlClient(ns, name=f"{ns.strip('/')}_client") as client, NodeProcesses() as procs:
        store = {k: client.collect(k) for k in ("observation", "relevance", "residual", "q_values", "policy")}
        procs.start("decision_node", {"attribution": rule}, namespace=ns)
        assert client.wait_for_publishers(("relevance", "residual", "policy"), 60.0), procs.log("decision_node")[-3000:]
        bridge = procs.start(
            "sim_bridge_node",
            {"episodes": 1, "wait_for_subscribers": ["observation:2"], "env": json.dumps(FAST)},
            namespace=ns,
        )
        client.wait_done(120.0, alive=lambda: bridge.poll() is None)
        client.spin_until(lambda: False, 0.5)
        assert bridge.wait(10) == 0, procs.log("sim_bridge_node")[-3000:]
        return store


@pytest.mark.parametrize("rule", ["lrp", "lrp-ref"])
def test_relevance_and_residual_add_up_under_each_rule(rule):
    store = _run(f"/t_rule_{rule.replace('-', '_')}", rule)
    policy = decode_json(store["policy"][-1])
    assert policy["attribution"] == rule
    n_actions, n_features = policy["n_actions"], policy["n_features"]
    rel_codec, per_action = relevance_codec(n_actions, n_features), per_action_codec(n_actions)
    relevance = {k: r for k, r in (rel_codec.decode(m) for m in store["relevance"])}
    residual = {k: r for k, r in (per_action.decode(m) for m in store["residual"])}
    q = {k: r for k, r in (per_action.decode(m) for m in store["q_values"])}
    assert len(relevance) >= 3 and relevance.keys() == residual.keys() == q.keys()
    for key in relevance:  # the published contract: relevance + residual = Q, whatever the rule
        np.testing.assert_allclose(relevance[key].sum(-1) + residual[key], q[key], atol=1e-4, rtol=1e-4)
    if rule == "lrp-ref":  # the rows sum to Q(x) − Q(x₀): the residual holds Q(x₀) (plus what ε absorbed)
        q0 = np.asarray(policy["reference_q"])
        assert np.median([np.abs(r - q0).max() for r in residual.values()]) < 1e-3
        x0 = np.asarray(policy["reference"])
        codec = ObservationCodec(n_features)
        states = dict(codec.decode(m) for m in store["observation"])
        checked = 0
        for key, r in relevance.items():
            same = np.isclose(states[key], x0)  # e.g. every feature of an absent vehicle
            assert np.abs(r[:, same]).max(initial=0.0) < 1e-6
            checked += int(same.any())
        assert checked == len(relevance)
    else:
        assert policy["reference"] is None and policy["reference_q"] is None
