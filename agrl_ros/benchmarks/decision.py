"""Latency of one AGRL decision at batch 1, and LRP-KAN against captum's attribution on the same model.

A decision is everything of Algorithm 1's action selection: Q-values, LRP-KAN relevances at s and at the
perturbed s̃ for every action, D_a, and the choice. The per-step figures are timed on the engine the policy
uses (the fused kernel, ``agrl_ros.kernel``, unless it is off) and on the NumPy reference path, in
interleaved rounds so that both see the same machine; the batch figure is relevance for every state of a
run-sized batch on both. The reference-point rule (``lrp-ref``, ``agrl_ros.attribution``) is timed beside the
paper's on the same engine: its attribution alone, and a decision that publishes it (D_a stays the paper's),
with its cost as a ratio to the paper's rule from the same rounds. The baselines are captum's InputXGradient
(gradient × input, the gradient analogue of relevance) and IntegratedGradients, each for every action, on the
same PAE-KAN. The safety supervisor's check (``agrl_ros.supervisor``, issue 24's budget: 20 us p50) is timed in
the same rounds on a lane-change state with traffic in every slot, once where the maneuver passes and once where
it is vetoed and enforce ranks a replacement. One thread, medians and p99 over many repeats after warm-up, all in
one run.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np
import torch

from agrl_ros.attribution import lrp
from agrl_ros.exploration import AttributionGuidedPolicy
from agrl_ros.inference import NumpyPAEKAN
from agrl_ros.models import PAEKAN, count_parameters
from agrl_ros.supervisor import Supervisor
from msg_spec.observation import OBSERVATION

ROUNDS = 5  # interleaved rounds per pair of figures: drift on a shared machine hits both alike


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=3000, help="timed calls per figure (after warm-up)")
    parser.add_argument("--baseline-repeats", type=int, default=500, help="timed calls for the slower baselines")
    parser.add_argument("--batch", type=int, default=4096, help="states in the batch-mode figure (a recorded run)")
    parser.add_argument("--json", action="store_true", help="end with one JSON line")


def time_call(fn: Callable[[], object], repeats: int, warmup: int = 200) -> np.ndarray:
    """Microseconds per call, one sample per call."""
    for _ in range(warmup):
        fn()
    samples = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter_ns()
        fn()
        samples[i] = (time.perf_counter_ns() - start) / 1e3
    return samples


def time_rounds(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, np.ndarray]:
    """``time_call`` of every function, interleaved over ``ROUNDS`` rounds, samples pooled per function."""
    pooled: dict[str, list[np.ndarray]] = {key: [] for key in fns}
    for _ in range(ROUNDS):
        for key, fn in fns.items():
            pooled[key].append(time_call(fn, max(1, repeats // ROUNDS), warmup=50))
    return {key: np.concatenate(parts) for key, parts in pooled.items()}


def traffic_state(left_follower_dx: float) -> np.ndarray:
    """A scaled lane-change observation: the ego in lane 1 at 25 m/s, a vehicle in every slot; the left
    follower ``-left_follower_dx`` m behind closes at 4 m/s (near: a left change fails its gap)."""
    r = OBSERVATION
    rows = np.zeros((6, 6), dtype=np.float32)
    rows[0] = (1.0, 6.0 / r["boundary_range"], 10.0 / r["boundary_range"], 25.0 / r["ego_speed_range"], 0.0, 0.0)
    for i, (dx, dy, dvx) in enumerate(
        ((40.0, 0.0, -2.0), (50.0, -4.0, 1.0), (-left_follower_dx, -4.0, 4.0), (30.0, 4.0, -3.0), (-25.0, 4.0, 1.0)), 1
    ):
        rows[i] = (1.0, dx / r["x_range"], dy / r["y_range"], dvx / r["speed_range"], 0.0, 0.0)
    return rows.reshape(-1)


def states_per_second(fn: Callable[[np.ndarray], object], states: np.ndarray) -> float:
    start = time.perf_counter()
    fn(states)
    return len(states) / (time.perf_counter() - start)


def main(args: argparse.Namespace) -> int:
    from captum.attr import InputXGradient, IntegratedGradients  # only the benchmark needs captum

    from sim_bridge import feature_names

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = PAEKAN(36, 3).eval()
    names = feature_names(6)  # the lane-change observation's 36 names
    policy = AttributionGuidedPolicy(model, names, seed=0)
    policy_ref = AttributionGuidedPolicy(model, names, seed=0, attribution="lrp-ref")
    reference = AttributionGuidedPolicy(model, names, seed=0)
    reference.engine = NumpyPAEKAN(model)  # the NumPy path, whatever the default engine is
    engine = "fused" if type(policy.engine) is not NumpyPAEKAN else "numpy"
    rng = np.random.default_rng(0)
    state = rng.uniform(-1, 1, 36).astype(np.float32)
    state_t = torch.from_numpy(state).unsqueeze(0)
    actions = range(model.n_actions)

    def greedy(p: AttributionGuidedPolicy) -> Callable[[], object]:  # the maneuver of a greedy step, before LRP
        return lambda: p.q_values(state).argmax()

    def lrp_all_actions(p: AttributionGuidedPolicy) -> Callable[[], object]:  # forward + relevance, all actions
        return lambda: p.engine(state[None])

    def lrp_ref_all_actions(p: AttributionGuidedPolicy) -> Callable[[], object]:  # the same, against x₀
        return lambda: p.engine(state[None], p.reference)

    def lrp_torch() -> None:
        lrp(model, state_t)

    ixg, ig = InputXGradient(model), IntegratedGradients(model)
    supervisor = Supervisor("lane-change", "enforce")
    wants_left = np.array([1.0, 0.2, 0.5])  # the policy's Q: left first
    open_left, closed_left = traffic_state(40.0), traffic_state(8.0)
    assert not supervisor.check(open_left, wants_left).vetoed and supervisor.check(closed_left, wants_left).vetoed

    def input_x_gradient() -> None:
        for a in actions:
            ixg.attribute(state_t, target=a)

    def integrated_gradients() -> None:
        for a in actions:
            ig.attribute(state_t, target=a, n_steps=32)

    results = time_rounds(
        {
            "decision": lambda: policy.decide(state, epsilon=1.0),
            "decision_numpy": lambda: reference.decide(state, epsilon=1.0),
            "greedy_q": greedy(policy),
            "greedy_q_numpy": greedy(reference),
            "attribution": lrp_all_actions(policy),
            "attribution_numpy": lrp_all_actions(reference),
            "decision_ref": lambda: policy_ref.decide(state, epsilon=1.0),
            "attribution_ref": lrp_ref_all_actions(policy_ref),
            "supervisor_check": lambda: supervisor.check(open_left, wants_left),
            "supervisor_veto": lambda: supervisor.check(closed_left, wants_left),
        },
        args.repeats,
    )
    results |= {
        "attribution_torch": time_call(lrp_torch, args.repeats),
        "baseline_attribution": time_call(input_x_gradient, args.baseline_repeats, warmup=50),
        "integrated_gradients": time_call(integrated_gradients, max(100, args.baseline_repeats // 5), warmup=20),
    }
    labels = {
        "decision": f"AGRL decision (Q, LRP at s and s~, D_a, choice), {engine}",
        "decision_numpy": "AGRL decision, NumPy path",
        "greedy_q": f"greedy Q (forward pass alone: the early maneuver), {engine}",
        "greedy_q_numpy": "greedy Q, NumPy path",
        "attribution": f"LRP-KAN, all actions (forward + relevance), {engine}",
        "attribution_numpy": "LRP-KAN, all actions, NumPy path",
        "decision_ref": f"AGRL decision publishing lrp-ref (D_a: the paper's rule), {engine}",
        "attribution_ref": f"lrp-ref, all actions (forward at s and x0 + relevance), {engine}",
        "supervisor_check": "supervisor check, the maneuver passes (every slot full)",
        "supervisor_veto": "supervisor check, vetoed (enforce ranks a replacement)",
        "attribution_torch": "LRP-KAN in torch (training path), all actions",
        "baseline_attribution": "captum InputXGradient, all actions",
        "integrated_gradients": "captum IntegratedGradients (32 steps), all actions",
    }
    batch = rng.uniform(-1, 1, (args.batch, 36)).astype(np.float32)
    batch[:, ::6] = (batch[:, ::6] > 0).astype(np.float32)  # presence flags, as in a recorded run
    rates: dict[str, list[float]] = {"batch": [], "batch_numpy": []}
    for _ in range(2 * ROUNDS):  # a pass takes tens of ms: more rounds for a steadier median
        rates["batch"].append(states_per_second(policy.engine, batch))
        rates["batch_numpy"].append(states_per_second(reference.engine, batch))
    batch_rate = {key: float(np.median(v)) for key, v in rates.items()}

    def ratio(key: str) -> float:  # NumPy path / default engine, medians of the same run: > 1 is faster
        return round(float(np.median(results[f"{key}_numpy"]) / np.median(results[key])), 2)

    def cost(key: str, base: str) -> float:  # median of key / median of base, same run: > 1 is slower
        return round(float(np.median(results[key]) / np.median(results[base])), 2)

    print(f"PAE-KAN(36, 3): {count_parameters(model)} parameters; batch 1, 1 thread; engine: {engine}")
    for key, samples in results.items():
        print(f"  {labels[key]:<62} p50 {np.median(samples):9.1f} us   p99 {np.percentile(samples, 99):9.1f} us")
    speedup = np.median(results["baseline_attribution"]) / np.median(results["attribution"])
    print(f"  LRP-KAN vs InputXGradient: {speedup:.1f}x faster (medians, same run)")
    print(
        f"  {engine} vs NumPy path: decision {ratio('decision')}x, greedy Q {ratio('greedy_q')}x, "
        f"LRP-KAN {ratio('attribution')}x faster (medians, same run)"
    )
    print(
        f"  lrp-ref / lrp on {engine}: decision {cost('decision_ref', 'decision')}x, "
        f"attribution {cost('attribution_ref', 'attribution')}x (medians, same run; issue 25's bound: 2x)"
    )
    print(
        f"  supervisor check / greedy Q on {engine}: passes {cost('supervisor_check', 'greedy_q')}x, vetoed "
        f"{cost('supervisor_veto', 'greedy_q')}x (medians, same run; issue 24's budget: 20 us p50)"
    )
    print(
        f"  batch mode, relevance for {args.batch} states: {engine} {batch_rate['batch']:,.0f} states/s, NumPy "
        f"path {batch_rate['batch_numpy']:,.0f} states/s ({batch_rate['batch'] / batch_rate['batch_numpy']:.1f}x)"
    )
    if args.json:
        summary = {
            "params": count_parameters(model),
            "threads": 1,
            "engine": engine,
            "lrp_vs_baseline": round(float(speedup), 2),
        }
        for key, samples in results.items():
            summary[f"{key}_p50_us"] = round(float(np.median(samples)), 1)
            summary[f"{key}_p99_us"] = round(float(np.percentile(samples, 99)), 1)
        for key in ("decision", "greedy_q", "attribution"):
            summary[f"{key}_vs_numpy"] = ratio(key)
        summary["decision_ref_vs_lrp"] = cost("decision_ref", "decision")
        summary["attribution_ref_vs_lrp"] = cost("attribution_ref", "attribution")
        summary["supervisor_check_vs_greedy_q"] = cost("supervisor_check", "greedy_q")
        summary["supervisor_veto_vs_greedy_q"] = cost("supervisor_veto", "greedy_q")
        summary["batch_states"] = args.batch
        summary |= {f"{key}_states_per_s": round(rate) for key, rate in batch_rate.items()}
        summary["batch_vs_numpy"] = round(batch_rate["batch"] / batch_rate["batch_numpy"], 2)
        print(json.dumps(summary))
    return 0
