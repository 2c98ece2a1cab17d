"""Synthetic batches in the dataset's batch format, for tests and smoke runs (no files needed)."""

from __future__ import annotations

import torch

from anchortools.dataset.prompts import anchor_suffix, nav_text, speed_text

__all__ = ["synthetic_anchors", "synthetic_batch"]

_KINDS = ("driving", "commentary", "vqa", "dream")


def synthetic_anchors(k: int, steps: int, seed: int = 0) -> torch.Tensor:
    """``(K, T, 2)`` fan of constant-speed, constant-curvature anchors (metres)."""
    g = torch.Generator().manual_seed(seed)
    speed = 2.0 + 12.0 * torch.rand(k, generator=g)
    curv = 0.08 * (torch.rand(k, generator=g) * 2 - 1)
    s = speed[:, None] * 0.25 * torch.arange(1, steps + 1)[None]  # arc length
    theta = s * curv[:, None]
    x = torch.where(curv.abs()[:, None] > 1e-6, torch.sin(theta) / curv[:, None], s)
    y = torch.where(curv.abs()[:, None] > 1e-6, (1 - torch.cos(theta)) / curv[:, None], 0 * s)
    return torch.stack([x, y], dim=-1).float()


def synthetic_batch(anchors: torch.Tensor, batch_size: int, history_steps: int,
                    max_agents: int, agent_features: int = 8, top_n: int = 4,
                    noise: float = 0.3, seed: int = 0) -> dict:
    """A collated batch: each trajectory is a random anchor plus Gaussian noise (``noise`` m),
    soft targets over its ``top_n`` nearest anchors (paper distance, gamma 0.5), prompts and
    answers in the dataset's format (all four kinds)."""
    g = torch.Generator().manual_seed(seed)
    k, t, _ = anchors.shape
    b = batch_size
    ids = torch.randint(0, k, (b,), generator=g)
    traj = anchors[ids] + noise * torch.randn(b, t, 2, generator=g)
    d = (traj[:, None] - anchors[None]).norm(dim=-1).mean(-1)  # (B, K)
    dist, order = d.sort(dim=1)
    topn_ids, topn_d = order[:, :top_n], dist[:, :top_n]
    w = torch.softmax(-topn_d / 0.5, dim=1)
    speed = traj[:, 0].norm(dim=-1) / 0.25
    command = torch.randint(1, 7, (b,), generator=g)
    tp = traj[:, -1] * 2 + torch.randn(b, 2, generator=g)
    mask = torch.rand(b, max_agents, generator=g) < 0.6
    agents = torch.randn(b, max_agents, agent_features, generator=g) * 10 * mask[..., None]
    prompts, answers, kinds = [], [], []
    for i in range(b):
        kind = _KINDS[i % len(_KINDS)]
        nav = nav_text(int(command[i]), tp[i].numpy(), i % 2 == 1)
        head = f"{speed_text(float(speed[i]))} {nav}"
        suffix = anchor_suffix(int(order[i, 0]))
        if kind == "driving":
            prompt, ans = f"{head} Predict the waypoints.", f"Waypoints: {suffix}"
        elif kind == "commentary":
            prompt = f"{head} What should the ego do next?"
            ans = f"Follow the route and maintain speed. Waypoints: {suffix}"
        elif kind == "vqa":
            prompt = f"{head} Q: What is the current speed of the ego vehicle?"
            ans = f"A: The ego vehicle drives at {float(speed[i]):.1f} m/s. Waypoints: {suffix}"
        else:
            prompt = f"<INSTRUCTION_FOLLOWING> {head} Slow down."
            ans = f"Following the given instruction. Waypoints: {suffix}"
        prompts.append(prompt)
        answers.append(ans)
        kinds.append(kind)
    return {
        "trajectory": traj,
        "history": -traj[:, :history_steps].flip(1) if history_steps <= t
        else torch.randn(b, history_steps, 2, generator=g),
        "path": traj.clone(),
        "target_point": tp,
        "target_point_next": tp * 1.5,
        "speed": speed,
        "agents": agents,
        "agents_mask": mask,
        "topn_ids": topn_ids,
        "topn_weights": w,
        "anchor_id": order[:, 0].clone(),
        "anchor_dist": dist[:, 0].clone(),
        "command": command,
        "prompt": prompts,
        "answer": answers,
        "kind": kinds,
    }
