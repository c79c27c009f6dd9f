"""Learner update time per batch for each backbone, and training decisions/s with and without learning.

Update time: one ``Agent.learn()`` (sample 256, TD target, backward, Adam, soft update) on a filled buffer.
Decisions/s: the real scenario env in the loop (act → step → observe [→ learn]), with and without the
simulator's share (the agent-only rate counts just act + observe [+ learn]). ε is held at 0.3 so AGRL's
exploratory attribution pass runs on about a third of the decisions.

``--fused``: instead, ms per seed-update of the fused KAN training step (``agrl_ros.kan_update``) for S seeds
per call (``--seeds``, numba threads ``--numba-threads``) against ``Agent.learn`` in the same run, each
update drawing its batch from replay as ``Agent.learn`` does (``FusedKANUpdate.gather`` for the fused one);
also the kernel alone on a batch already stacked. Times are the best of ``--repeats`` rounds (the machine is
shared: the least disturbed), as wall and as process CPU time.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

BACKBONES = {
    "dqn": "MLP [256, 256]",
    "ddqn": "MLP [256, 256], double",
    "dueling": "MLP [256, 256], dueling",
    "kan-idrl": "KAN [36-6-(1+A)]",
    "agrl-uniform-pa": "PAE-KAN (gate)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--steps", type=int, default=150, help="env decisions per decisions/s measurement")
    parser.add_argument("--methods", nargs="*", default=["dueling", "kan-idrl", "agrl"])
    parser.add_argument("--scenario", default="lane-change")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--fused", action="store_true", help="only the fused KAN update against Agent.learn")
    parser.add_argument("--seeds", type=int, nargs="*", default=[1, 4, 16], help="seeds per fused call (--fused)")
    parser.add_argument("--numba-threads", type=int, nargs="*", default=[1], help="numba threads (--fused)")
    parser.add_argument("--repeats", type=int, default=5, help="rounds per figure, the best is kept (--fused)")


def _fill(agent, n: int, rng: np.random.Generator) -> None:
    f = len(agent.feature_names)
    for _ in range(n):
        s, s2 = rng.uniform(-1, 1, f).astype(np.float32), rng.uniform(-1, 1, f).astype(np.float32)
        agent.observe(s, int(rng.integers(len(agent.action_names))), float(rng.normal()), s2, False, False)


def update_time(method: str, feature_names, action_names, scenario: str, updates: int) -> float:
    from agrl_ros.agents import build_agent

    agent = build_agent(method, feature_names, action_names, scenario, 0, buffer_size=10_000)
    _fill(agent, 2_000, np.random.default_rng(0))
    for _ in range(5):
        agent.learn()
    start = time.perf_counter()
    for _ in range(updates):
        agent.learn()
    return (time.perf_counter() - start) / updates


def decisions_per_second(method: str, scenario: str, steps: int, learn: bool, prior) -> tuple[float, float]:
    """(loop decisions/s including the simulator, agent-only decisions/s: act + observe [+ learn])."""
    from agrl_ros.agents import build_agent
    from agrl_ros.training import make_env

    env = make_env(scenario, {"road_engine": "fast"})
    names = env.unwrapped.feature_names, env.unwrapped.action_names
    agent = build_agent(
        method,
        *names,
        scenario,
        0,
        prior=prior if method.startswith("agrl") else None,
        buffer_size=10_000,
        eps_decay=0.0,
        eps_start=0.3,
        eps_end=0.3,
    )
    _fill(agent, 300, np.random.default_rng(0))
    obs, _ = env.reset(seed=0)
    agent_s, start = 0.0, time.perf_counter()
    for _ in range(steps):
        t0 = time.perf_counter()
        d = agent.act(obs)
        agent_s += time.perf_counter() - t0
        next_obs, r, term, trunc, _ = env.step(d.action)
        t0 = time.perf_counter()
        agent.observe(obs, d.action, r, next_obs, term, trunc)
        if learn:
            agent.learn()
        agent_s += time.perf_counter() - t0
        obs = env.reset()[0] if term or trunc else next_obs
    env.close()
    return steps / (time.perf_counter() - start), steps / agent_s


def _best_ms(run, calls: int, repeats: int) -> tuple[float, float]:
    """(wall ms, process CPU ms) per call of ``run``, each the best of ``repeats`` rounds of ``calls`` calls.
    CPU time counts every thread of the process and none of the time others' processes hold the cores."""
    run()
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        for _ in range(calls):
            run()
        wall = min(wall, (time.perf_counter() - start) / calls)
        cpu = min(cpu, (time.process_time() - start_cpu) / calls)
    return 1e3 * wall, 1e3 * cpu


def fused_update_ms(method: str, features, actions, scenario: str, args: argparse.Namespace) -> dict:
    """Per seed-update ms of Agent.learn and of FusedKANUpdate for each S and numba thread count."""
    from agrl_ros.agents import build_agent
    from agrl_ros.kan_update import FusedKANUpdate

    prior = torch.rand(len(features), generator=torch.Generator().manual_seed(0)) if method == "agrl" else None

    def agents(n: int) -> list:
        out = []
        for seed in range(n):
            agent = build_agent(method, features, actions, scenario, seed, prior=prior, buffer_size=10_000)
            _fill(agent, 2_000, np.random.default_rng(seed))
            out.append(agent)
        return out

    (reference,) = agents(1)
    calls = max(10, args.updates // 4)
    torch_wall, torch_cpu = _best_ms(reference.learn, calls, args.repeats)
    result = {"torch_ms": round(torch_wall, 4), "torch_cpu_ms": round(torch_cpu, 4), "fused": {}}
    print(f"fused   {method:<16} torch Agent.learn {torch_wall:7.3f} ms per update ({torch_cpu:6.3f} CPU ms)")
    for threads in args.numba_threads:
        for n_seeds in args.seeds:
            seeds = agents(n_seeds)
            fused = FusedKANUpdate(seeds, threads=threads)

            def sampled(seeds=seeds, fused=fused) -> None:  # as Agent.learn: draw and gather, then the step
                fused.update(fused.gather([a.replay.draw(a.config.batch_size) for a in seeds]))

            stacked = fused.stack([a.replay.gather(a.replay.draw(a.config.batch_size)) for a in seeds])
            per_call = max(3, calls // n_seeds)
            wall, cpu = (t / n_seeds for t in _best_ms(sampled, per_call, args.repeats))
            kernel_wall, kernel_cpu = (
                t / n_seeds for t in _best_ms(lambda f=fused, b=stacked: f.update(b), per_call, args.repeats)
            )
            result["fused"][f"S={n_seeds},threads={threads}"] = {
                "ms_per_seed_update": round(wall, 4),
                "cpu_ms_per_seed_update": round(cpu, 4),
                "kernel_ms_per_seed_update": round(kernel_wall, 4),
                "kernel_cpu_ms_per_seed_update": round(kernel_cpu, 4),
                "speedup_vs_torch": round(torch_wall / wall, 2),
                "cpu_speedup_vs_torch": round(torch_cpu / cpu, 2),
            }
            print(
                f"fused   {method:<16} S={n_seeds:<3} numba threads {threads}: {wall:6.3f} ms per seed-update "
                f"({cpu:6.3f} CPU ms; kernel alone {kernel_wall:6.3f} / {kernel_cpu:6.3f} CPU ms), "
                f"{torch_wall / wall:4.1f}x torch ({torch_cpu / cpu:4.1f}x in CPU time)"
            )
    return result


def main(args: argparse.Namespace) -> int:
    from agrl_ros.checkpoint import load_prior, shipped_prior_path
    from agrl_ros.training import env_names, make_env

    torch.set_num_threads(args.threads)
    if args.fused:
        env = make_env(args.scenario, {"road_engine": "fast"})
        features, actions = env_names(env)
        env.close()
        methods = [m for m in args.methods if m in ("kan-idrl", "agrl", "agrl-uniform-pa")] or ["agrl"]
        fused = {"threads": args.threads, "batch": 256}
        for method in methods:
            fused[method] = fused_update_ms(method, features, actions, args.scenario, args)
        if args.json:
            print(json.dumps(fused))
        return 0
    env = make_env(args.scenario, {"road_engine": "fast"})
    features, actions = env_names(env)
    env.close()
    result: dict = {"threads": args.threads, "batch": 256, "update_ms": {}, "decisions_per_s": {}}
    for method, label in BACKBONES.items():
        ms = 1e3 * update_time(method, features, actions, args.scenario, args.updates)
        result["update_ms"][method] = round(ms, 3)
        print(f"update  {method:<16} {label:<26} {ms:8.2f} ms/batch")
    prior = load_prior(shipped_prior_path())
    for method in args.methods:
        for learn in (False, True):
            loop, agent_only = decisions_per_second(method, args.scenario, args.steps, learn, prior)
            key = f"{method}{'+learn' if learn else ''}"
            result["decisions_per_s"][key] = {"loop": round(loop, 2), "agent_only": round(agent_only, 1)}
            print(
                f"decide  {key:<22} ε=0.3 {loop:8.1f} decisions/s with the {args.scenario} simulator, "
                f"{agent_only:8.1f}/s agent alone"
            )
    if args.json:
        print(json.dumps(result))
    return 0
