"""Latency of one AGRL decision at batch 1, and LRP-KAN against captum's attribution on the same model.

A decision is everything of Algorithm 1's action selection: Q-values, LRP-KAN relevances at s and at the
perturbed s̃ for every action, D_a, and the choice. The baselines are captum's InputXGradient (gradient ×
input, the gradient analogue of relevance) and IntegratedGradients, each for every action, on the same
PAE-KAN. One thread, medians and p99 over many repeats after warm-up, all in one run.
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
from agrl_ros.models import PAEKAN, count_parameters


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=3000, help="timed calls per figure (after warm-up)")
    parser.add_argument("--baseline-repeats", type=int, default=500, help="timed calls for the slower baselines")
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


def main(args: argparse.Namespace) -> int:
    from captum.attr import InputXGradient, IntegratedGradients  # only the benchmark needs captum

    from sim_bridge import feature_names

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = PAEKAN(36, 3).eval()
    names = feature_names(6)  # the lane-change observation's 36 names
    policy = AttributionGuidedPolicy(model, names, seed=0)
    rng = np.random.default_rng(0)
    state = rng.uniform(-1, 1, 36).astype(np.float32)
    state_t = torch.from_numpy(state).unsqueeze(0)
    actions = range(model.n_actions)

    def greedy() -> None:  # what the decision node hands over as the maneuver on a greedy step, before LRP
        policy.q_values(state).argmax()

    def lrp_all_actions() -> None:  # what the decision path runs: NumPy forward + relevance, all actions
        policy.engine(state[None])

    def lrp_torch() -> None:
        lrp(model, state_t)

    ixg, ig = InputXGradient(model), IntegratedGradients(model)

    def input_x_gradient() -> None:
        for a in actions:
            ixg.attribute(state_t, target=a)

    def integrated_gradients() -> None:
        for a in actions:
            ig.attribute(state_t, target=a, n_steps=32)

    results = {
        "decision": time_call(lambda: policy.decide(state, epsilon=1.0), args.repeats),
        "greedy_q": time_call(greedy, args.repeats),
        "attribution": time_call(lrp_all_actions, args.repeats),
        "attribution_torch": time_call(lrp_torch, args.repeats),
        "baseline_attribution": time_call(input_x_gradient, args.baseline_repeats, warmup=50),
        "integrated_gradients": time_call(integrated_gradients, max(100, args.baseline_repeats // 5), warmup=20),
    }
    labels = {
        "decision": "AGRL decision (Q, LRP at s and s~, D_a, choice)",
        "greedy_q": "greedy Q (forward pass alone: the early maneuver)",
        "attribution": "LRP-KAN, all actions (forward + relevance)",
        "attribution_torch": "LRP-KAN in torch (training path), all actions",
        "baseline_attribution": "captum InputXGradient, all actions",
        "integrated_gradients": "captum IntegratedGradients (32 steps), all actions",
    }
    print(f"PAE-KAN(36, 3): {count_parameters(model)} parameters; batch 1, 1 thread")
    for key, samples in results.items():
        print(f"  {labels[key]:<52} p50 {np.median(samples):9.1f} us   p99 {np.percentile(samples, 99):9.1f} us")
    speedup = np.median(results["baseline_attribution"]) / np.median(results["attribution"])
    print(f"  LRP-KAN vs InputXGradient: {speedup:.1f}x faster (medians, same run)")
    if args.json:
        summary = {"params": count_parameters(model), "threads": 1, "lrp_vs_baseline": round(float(speedup), 2)}
        for key, samples in results.items():
            summary[f"{key}_p50_us"] = round(float(np.median(samples)), 1)
            summary[f"{key}_p99_us"] = round(float(np.percentile(samples, 99)), 1)
        print(json.dumps(summary))
    return 0
