"""One seed's learner state as flat float32 vectors, shared with its torch modules (the fused and stacked updates).

``take_over`` is what ``kan_update.FusedKANUpdate`` and ``mlp_update.StackedMLPUpdate`` do to each agent they
are given: the parameters, the target network's parameters and both Adam moments become one vector each, in
``model.parameters()`` order, and Adam's step counts one small vector; then every torch tensor that held them
(parameter ``.data``, the optimiser's ``exp_avg`` / ``exp_avg_sq`` / ``step``) is made a view of those vectors.
So a step the update writes into the vectors is at once what ``Agent.learn``, ``Agent.save`` and checkpoints see,
and the vectors are separate allocations per seed, so one seed's checkpoint holds only its own tensors.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from agrl_ros.agents import Agent
from agrl_ros.inference import make_engine

MOMENTS = ("p", "t", "m", "v")  # parameters, target parameters, Adam's exp_avg and exp_avg_sq


def take_over(
    agent: Agent, n_params: int, split: Callable[[Tensor], list[Tensor]], step_slots: Sequence[int], n_steps: int
) -> dict[str, np.ndarray]:
    """Copy ``agent``'s parameters, target and Adam state into new vectors and point torch at them.

    ``split(vector)`` gives the views of one [n_params] vector, one per parameter tensor in ``model.parameters()``
    order; parameter k's Adam step is entry ``step_slots[k]`` of the [n_steps] step vector (every entry holds the
    same count: Adam steps all of a model's tensors together, which is checked). Returns the vectors ``p``, ``t``,
    ``m``, ``v`` [n_params] and ``step`` [n_steps], as NumPy arrays whose memory torch's tensors now share.
    """
    params, targets = list(agent.model.parameters()), list(agent.target.parameters())
    states = [agent.optimizer.state.get(q) for q in params]
    counts = {float(state["step"]) if state else 0.0 for state in states}
    if len(counts) != 1:
        raise ValueError(f"seed {agent.seed}: Adam's parameters have taken different numbers of steps")
    vectors = {key: np.zeros(n_params, np.float32) for key in MOMENTS}
    views = {key: split(torch.from_numpy(vector)) for key, vector in vectors.items()}
    for k, (param, target, state) in enumerate(zip(params, targets, states, strict=True)):
        views["p"][k].copy_(param.detach())
        views["t"][k].copy_(target.detach())
        if state:
            views["m"][k].copy_(state["exp_avg"])
            views["v"][k].copy_(state["exp_avg_sq"])
    steps = np.full(n_steps, counts.pop(), np.float32)  # float32, as torch's Adam keeps its step
    step_views = torch.from_numpy(steps)
    for k, (param, target) in enumerate(zip(params, targets, strict=True)):
        param.data, target.data = views["p"][k], views["t"][k]
        agent.optimizer.state[param] = {
            "step": step_views[step_slots[k]],
            "exp_avg": views["m"][k],
            "exp_avg_sq": views["v"][k],
        }
    if agent.policy.engine is not None:  # the decision engine held views of the old parameter storage
        agent.policy.engine = make_engine(agent.model)
    return {**vectors, "step": steps}
