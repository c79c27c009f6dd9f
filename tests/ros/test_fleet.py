"""A fleet over DDS (issue 13 §2): two actor pairs and one trainer in real processes."""

from __future__ import annotations

from pathlib import Path

from agrl_ros.commands.fleet import problems, run_fleet
from agrl_ros.nodes.fleet import actor_epsilon, plan

SMALL = {"buffer_size": 2000, "learning_starts": 8, "batch_size": 8}


def test_plan_gives_each_actor_its_namespace_seed_and_exploration():
    nodes = plan(3, "/fleet", "merging", "dueling", seed=5, steps_per_actor=40, use_sim_time=True)
    assert len({n.label for n in nodes}) == len(nodes) == 7
    (trainer,) = [n for n in nodes if n.executable == "trainer_node"]
    assert trainer.namespace == "/fleet" and trainer.params["actors"] == ["actor0", "actor1", "actor2"]
    assert "use_sim_time" not in trainer.params  # it hears three clocks at three paces
    deciders = [n for n in nodes if n.executable == "decision_node"]
    bridges = [n for n in nodes if n.executable == "sim_bridge_node"]
    assert [n.namespace for n in deciders] == [n.namespace for n in bridges] == [f"/fleet/actor{i}" for i in range(3)]
    assert all(n.remap == {"/clock": "clock", "checkpoint": "/fleet/checkpoint"} for n in deciders)
    eps = [n.params["epsilon_start"] for n in deciders]
    assert eps == [n.params["epsilon_end"] for n in deciders] == [0.4, 0.4**4.5, 0.4**8]  # Ape-X: ε^(1 + 7i/(N-1))
    assert len({n.params["seed"] for n in bridges}) == 3 and all(n.params["max_steps"] == 40 for n in bridges)
    assert actor_epsilon(0, 1) == 0.4
    single = plan(0, "agrl", trainer=False)
    assert [(n.executable, n.namespace) for n in single] == [("decision_node", "/agrl"), ("sim_bridge_node", "/agrl")]


def test_two_actors_feed_one_trainer_and_both_reload_its_policy(tmp_path: Path):
    result = run_fleet(
        2,
        "lane-change",
        "agrl",
        80,
        out=tmp_path,
        checkpoint_every=20,
        settings=SMALL,
        env={"duration": 10},
        timeout=300.0,
        progress=False,
    )
    assert not problems(result), (problems(result), result)
    for ns, actor in result["per_actor"].items():
        # every transition each actor published reached the learner: none lost, none rejected
        assert actor["published"] >= 40 and actor["received"] == actor["published"], (ns, actor)
        assert actor["gaps"] == 0 and actor["rejected"] == 0
        # the learner's checkpoints reached this actor's decision node, which now decides with one of them
        assert actor["policy_reloads"] >= 1 and Path(actor["policy"]).parent == tmp_path, (ns, actor)
    assert result["received"] == result["trainer_transitions"] == result["published"]
    assert result["updates"] > 0
    # the final checkpoint (everything learned) was announced while the fleet was up, and both run it
    final = Path(result["final_checkpoint"])
    assert final.name == f"agrl_lane-change_{result['published']:08d}.pt"
    assert all(actor["policy"] == str(final) for actor in result["per_actor"].values())
