"""Who may change the policy (issue 23): a running decision node installs an announced checkpoint only from
its checkpoint_dirs and only if the bytes match the announced content hash; a refusal keeps the old policy,
is logged with its path and counted on decision/status."""

from __future__ import annotations

import shutil

from agrl_ros.checkpoint import file_sha256, shipped_policy_path
from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import checkpoint_payload, decode_json, encode_json

NS = "/t_guard"


def test_outside_the_allowlist_or_a_wrong_hash_is_refused(tmp_path):
    allowed, elsewhere = tmp_path / "allowed", tmp_path / "elsewhere"
    allowed.mkdir()
    elsewhere.mkdir()
    inside, outside = allowed / "policy.pt", elsewhere / "policy.pt"
    for path in (inside, outside):
        shutil.copy(shipped_policy_path(), path)  # a valid policy: only where it lies and its hash decide
    with AgrlClient(NS, name="t_guard_client") as client, NodeProcesses() as procs:
        statuses, policies = client.collect("status"), client.collect("policy")
        procs.start("decision_node", {"checkpoint_dirs": [str(allowed)]}, namespace=NS)
        announce = publisher(client.node, "checkpoint")
        assert client.spin_until(lambda: announce.get_subscription_count() > 0 and bool(policies), 60.0)

        def refused(n):
            ok = lambda: bool(statuses) and decode_json(statuses[-1])["refused_checkpoints"] >= n  # noqa: E731
            assert client.spin_until(ok, 10.0), procs.log("decision_node")[-2000:]
            return decode_json(statuses[-1])["last_refusal"]

        announce.publish(encode_json(checkpoint_payload(str(outside), 1, "lane-change", "agrl", file_sha256(outside))))
        assert f"{outside} is outside checkpoint_dirs ({allowed})" in refused(1)
        announce.publish(encode_json(checkpoint_payload(str(inside), 2, "lane-change", "agrl", "0" * 64)))
        assert "content hash mismatch" in refused(2) and str(inside) in procs.log("decision_node")
        announce.publish(encode_json(checkpoint_payload(str(inside), 3, "lane-change", "agrl", file_sha256(inside))))
        reloaded = lambda: decode_json(policies[-1])["path"] == str(inside)  # noqa: E731
        assert client.spin_until(reloaded, 10.0), procs.log("decision_node")[-2000:]
    assert decode_json(policies[-1])["reloads"] == 1  # only the good one
