"""Equivalence of the jit engine with stock highway-env: one step from imported states, and whole episodes.

``python -m sim_bridge.jit_check --states 10000 --episodes 200 --json`` (``--workers N`` spreads the work):

- one step: states sampled from stock episodes (random and expert actions alternate by episode, all three
  scenarios); at each, the stock road's full state is imported into the jit engine (with a copy of the env's
  random generator), both step once with the same action, and the next states are compared: every entity's
  position, heading, speed, timer, target speed and action to ``--tol`` (1e-6 m, m/s, rad, s), the same lane,
  target lane, crash flag and entity count (lane-change starts, crashes, merges, spawns), the observation,
  reward, termination and info;
- whole episodes: ``keep``, ``random`` and ``expert`` (sim_bridge.reference) on held-out seeds on both engines in
  lock step: return, success and collision rates with stock's 95 % confidence interval, and the first decision
  where the two episodes' observations differ by more than ``--tol`` (or their ends differ).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import multiprocessing as mp
import statistics
import sys
from typing import Any

import numpy as np

SCENARIO_NAMES = ("lane-change", "yielding", "merging")
POLICY_NAMES = ("keep", "random", "expert")
TOL = 1e-6
HELD_OUT = 700_000  # first seed of the whole-episode comparison (training and tests use small seeds)
CONTINUOUS = ("x", "y", "heading", "speed", "timer", "target_speed", "acceleration", "steering")


def _road_state(road: Any) -> tuple[np.ndarray, list[tuple]]:
    """(continuous [n, 8], discrete [(kind, lane, target lane, crashed)]) of a highway-env road."""
    from sim_bridge.jit_state import _kind

    rows, discrete = [], []
    for e in list(road.vehicles) + list(road.objects):
        vehicle = hasattr(e, "target_lane_index")
        rows.append(
            [
                *e.position,
                e.heading,
                e.speed,
                getattr(e, "timer", 0.0),
                getattr(e, "target_speed", 0.0),
                e.action["acceleration"] if vehicle else 0.0,
                e.action["steering"] if vehicle else 0.0,
            ]
        )
        discrete.append((_kind(e), e.lane_index, e.target_lane_index if vehicle else None, bool(e.crashed)))
    return np.array(rows, dtype=float).reshape(-1, len(CONTINUOUS)), discrete


def _jit_state(engine: Any) -> tuple[np.ndarray, list[tuple]]:
    from sim_bridge import jit_state as js

    b, idx = engine.batch, engine.tables.indexes
    n = int(b.env_i[0, js.N_VEH] + b.env_i[0, js.N_OBJ])
    f, iv = b.f[0], b.iv[0]
    fields = (js.X, js.Y, js.HEADING, js.SPEED, js.TIMER, js.TARGET_SPEED, js.ACC, js.STEER)
    rows = np.array([[f[k, e] for k in fields] for e in range(n)]).reshape(-1, len(CONTINUOUS))
    discrete = []
    for e in range(n):
        kind = int(iv[js.KIND, e])
        target = idx[iv[js.TARGET_LANE, e]] if kind != js.OBSTACLE else None
        discrete.append((kind, idx[iv[js.LANE, e]], target, bool(iv[js.CRASHED, e])))
    return rows, discrete


def compare(stock: tuple, jit: tuple, tol: float = TOL) -> tuple[str | None, float]:
    """(None or what differs, largest continuous difference) between two (obs, reward, term, trunc, info, state)."""
    (o1, r1, te1, tr1, i1, (c1, d1)), (o2, r2, te2, tr2, i2, (c2, d2)) = stock, jit
    if len(d1) != len(d2):
        return f"vehicle count {len(d1)} vs {len(d2)} (spawn or removal)", math.inf
    worst = float(np.max(np.abs(c1 - c2), initial=0.0))
    for n, (a, b) in enumerate(zip(d1, d2, strict=True)):
        if a[0] != b[0]:
            return f"entity {n} kind", worst
        if a[3] != b[3]:
            return f"entity {n} crash {a[3]} vs {b[3]}", worst
        if a[1] != b[1]:
            return f"entity {n} lane {a[1]} vs {b[1]}", worst
        if a[2] != b[2]:
            return f"entity {n} target lane {a[2]} vs {b[2]} (lane-change decision)", worst
    if (te1, tr1) != (te2, tr2):
        return "termination", worst
    if set(i1) != set(i2):
        return f"info keys {sorted(set(i1) ^ set(i2))}", worst
    info_diff = max(abs(float(i1[k]) - float(i2[k])) for k in i1)
    worst = max(worst, info_diff, abs(r1 - r2), float(np.max(np.abs(o1 - o2))))
    if worst > tol:
        column = CONTINUOUS[int(np.argmax(np.max(np.abs(c1 - c2), axis=0)))] if len(c1) else "-"
        return f"continuous difference {worst:.3g} (largest state column: {column})", worst
    return None, worst


def one_step_states(
    scenario: str, n_states: int, first_seed: int, tol: float = TOL, reference: str = "stock"
) -> dict[str, Any]:
    """Compare one jit step with one stock (or ``reference``) step from ``n_states`` states of its episodes."""
    import sim_bridge
    from sim_bridge.jit_env import JitEngine
    from sim_bridge.reference import make_policy

    agree, worst, disagreements, done = 0, 0.0, [], 0
    episode = 0
    while done < n_states:
        seed = first_seed + episode
        env = sim_bridge.make(scenario, road_engine=reference)
        obs, _ = env.reset(seed=seed)
        policy = make_policy("random" if episode % 2 == 0 else "expert", env, seed)
        u = env.unwrapped
        engine = JitEngine([u])
        decision = 0
        while done < n_states:
            action = int(policy(obs))
            engine.load(0)
            engine.rngs[0] = copy.deepcopy(u.np_random)
            obs, reward, terminated, truncated, info = env.step(action)
            stock = (obs, reward, terminated, truncated, info, _road_state(u.road))
            engine.step(np.array([action], dtype=np.int64), np.ones(1, dtype=np.bool_))
            jit = (
                engine.batch.obs[0].copy(),
                float(engine.batch.reward[0]),
                bool(engine.batch.info[0, 12]),
                bool(engine.batch.info[0, 13]),
                engine.info(0),
                _jit_state(engine),
            )
            what, diff = compare(stock, jit, tol)
            done += 1
            if what is None:
                agree += 1
                worst = max(worst, diff)
            else:
                disagreements.append({"seed": seed, "decision": decision, "action": action, "what": what})
            decision += 1
            if terminated or truncated:
                break
        env.close()
        episode += 1
    return {"states": done, "agree": agree, "max_difference_agreeing": worst, "disagreements": disagreements}


def episode_pair(
    scenario: str, policy_name: str, seed: int, tol: float = TOL, reference: str = "stock"
) -> dict[str, Any]:
    """One seeded episode on stock (or ``reference``) and on jit in lock step: both summaries (``"stock"``,
    ``"jit"``) and the first decision where they differ (None: never)."""
    import sim_bridge
    from sim_bridge.metrics import EpisodeMetrics
    from sim_bridge.reference import make_policy

    envs = [sim_bridge.make(scenario, road_engine=engine) for engine in (reference, "jit")]
    obs = [env.reset(seed=seed)[0] for env in envs]
    policies = [make_policy(policy_name, env, seed) for env in envs]
    metrics = [EpisodeMetrics(), EpisodeMetrics()]
    running = [True, True]
    first = None
    decision = 0
    while any(running):
        ends = []
        for n, env in enumerate(envs):
            if not running[n]:
                ends.append(True)
                continue
            obs[n], reward, terminated, truncated, info = env.step(int(policies[n](obs[n])))
            metrics[n].add(reward, info)
            running[n] = not (terminated or truncated)
            ends.append(not running[n])
        if first is None and (ends[0] != ends[1] or float(np.max(np.abs(obs[0] - obs[1]))) > tol):
            first = decision
        decision += 1
    for env in envs:
        env.close()
    stock, jit = (m.summary() for m in metrics)
    return {"seed": seed, "stock": stock, "jit": jit, "first_divergence": first, "decisions": decision}


def _mean_ci(values: list[float]) -> tuple[float, float, float]:
    mean = statistics.fmean(values)
    half = 1.96 * statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else 0.0
    return mean, mean - half, mean + half


def _rate_ci(flags: list[bool]) -> tuple[float, float, float]:
    """Rate and its Wilson 95 % interval."""
    n, p, z = len(flags), statistics.fmean(flags), 1.96
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return p, centre - half, centre + half


def _same_summary(pair: dict[str, Any], tol: float = TOL) -> bool:
    """Every episode figure equal, to ``tol`` relative (sums of rewards round differently in their last bits)."""
    return all(abs(float(v) - float(pair["jit"][k])) <= tol * (1.0 + abs(float(v))) for k, v in pair["stock"].items())


def summarise_episodes(pairs: list[dict[str, Any]]) -> dict[str, Any]:
    """Stock's mean and 95 % CI of return, success and collision; jit's mean and whether it is inside."""
    out: dict[str, Any] = {"episodes": len(pairs)}
    for key, ci in (("return", _mean_ci), ("success", _rate_ci), ("collision", _rate_ci)):
        mean, lo, hi = ci([p["stock"][key] for p in pairs])
        jit = statistics.fmean(float(p["jit"][key]) for p in pairs)
        out[key] = {"stock": mean, "stock_ci": [lo, hi], "jit": jit, "within": bool(lo - 1e-12 <= jit <= hi + 1e-12)}
    firsts = [p["first_divergence"] for p in pairs]
    diverged = [f for f in firsts if f is not None]
    out["diverged"] = len(diverged)
    out["first_divergence_median"] = statistics.median(diverged) if diverged else None
    out["first_divergence"] = sorted(diverged)
    out["matching_episodes"] = sum(p["first_divergence"] is None and _same_summary(p) for p in pairs)
    return out


def _task(job: tuple) -> tuple[tuple, Any]:
    kind, *args = job
    if kind == "states":
        return job, one_step_states(*args)
    return job, episode_pair(*args)


def _warm() -> None:
    """Compile (or load) the kernels once before workers fork."""
    import sim_bridge

    env = sim_bridge.make("yielding", road_engine="jit")
    env.reset(seed=0)
    env.step(1)
    env.close()


def run(states: int, episodes: int, workers: int, tol: float = TOL, reference: str = "stock") -> dict[str, Any]:
    _warm()
    jobs: list[tuple] = []
    chunk = 100  # states per job, each from its own episodes
    per_scenario = [states // 3 + (1 if i < states % 3 else 0) for i in range(3)]
    for scenario, n in zip(SCENARIO_NAMES, per_scenario, strict=True):
        for j, start in enumerate(range(0, n, chunk)):
            jobs.append(("states", scenario, min(chunk, n - start), 10_000 * (j + 1), tol, reference))
    for scenario in SCENARIO_NAMES:
        for policy in POLICY_NAMES:
            for e in range(episodes):
                jobs.append(("episode", scenario, policy, HELD_OUT + e, tol, reference))
    if workers > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            results = pool.map(_task, jobs, chunksize=1)
    else:
        results = [_task(job) for job in jobs]
    one_step: dict[str, Any] = {}
    pairs: dict[tuple[str, str], list] = {}
    for job, result in results:
        if job[0] == "states":
            row = one_step.setdefault(
                job[1], {"states": 0, "agree": 0, "max_difference_agreeing": 0.0, "disagreements": []}
            )
            row["states"] += result["states"]
            row["agree"] += result["agree"]
            row["max_difference_agreeing"] = max(row["max_difference_agreeing"], result["max_difference_agreeing"])
            row["disagreements"] += [{"scenario": job[1], **d} for d in result["disagreements"]]
        else:
            pairs.setdefault((job[1], job[2]), []).append(result)
    for row in one_step.values():
        row["agree_rate"] = row["agree"] / row["states"]
    total = sum(r["states"] for r in one_step.values())
    agreed = sum(r["agree"] for r in one_step.values())
    whole = {f"{s}/{p}": summarise_episodes(v) for (s, p), v in sorted(pairs.items())}
    return {
        "reference": reference,
        "states": states,
        "tolerance": tol,
        "one_step": one_step,
        "one_step_agree_rate": agreed / total if total else None,
        "episodes": whole,
        "all_within_ci": all(v[k]["within"] for v in whole.values() for k in ("return", "success", "collision")),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.jit_check", description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=300, help="one-step states over the three scenarios")
    parser.add_argument("--episodes", type=int, default=20, help="held-out seeds per scenario and policy")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--tol", type=float, default=TOL)
    parser.add_argument(
        "--reference",
        choices=("stock", "fast"),
        default="stock",
        help="engine compared against: stock, or fast (bit-identical to stock: tests/sim/test_fast_road.py)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.states < 0 or args.episodes < 2 or args.workers < 1:
        print("jit_check: --states >= 0, --episodes >= 2 and --workers >= 1", file=sys.stderr)
        return 2
    result = run(args.states, args.episodes, args.workers, args.tol, args.reference)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"one step: {result['one_step_agree_rate']:.5f} of states agree to {args.tol}")
        for scenario, row in result["one_step"].items():
            print(f"  {scenario}: {row['agree']}/{row['states']}; disagreements: {row['disagreements']}")
        for key, row in result["episodes"].items():
            print(
                f"  {key}: "
                + ", ".join(
                    f"{k} stock {row[k]['stock']:.3f} jit {row[k]['jit']:.3f}"
                    f" {'in' if row[k]['within'] else 'OUT of'} CI"
                    for k in ("return", "success", "collision")
                )
                + f"; diverged {row['diverged']}/{row['episodes']} (median first {row['first_divergence_median']})"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
