"""Export a training run's actor as ONNX (pinned opset, dynamic batch axis) with its model card
(DESIGN.md): ``obs (B, D) float32, action_mask (B, 7) bool → probabilities (B, 7) float32``."""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import platform
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from airspace.observation import get_spec
from airspace.params import ACTION_NAMES, NUM_ACTIONS
from airspace.policy import CARD_FORMAT, INPUTS, OUTPUT, card_path, check_card, load_policy

from . import algorithm

#: ONNX opset of every export (onnxruntime ≥ 1.14 runs it).
OPSET = 18


def export_onnx(actor: nn.Module, obs_size: int, path: str | os.PathLike[str]) -> None:
    """Write ``actor`` (forward(obs, mask) → probabilities) as a self-contained ONNX file."""
    batch = torch.export.Dim("batch", min=1)
    obs = torch.zeros(2, obs_size)
    mask = torch.ones(2, NUM_ACTIONS, dtype=torch.bool)
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            actor.eval(),
            (obs, mask),
            input_names=list(INPUTS),
            output_names=[OUTPUT],
            opset_version=OPSET,
            dynamo=True,
            dynamic_shapes=({0: batch}, {0: batch}),
            verbose=False,
        )
    program.save(str(path), external_data=False)


def _policy_of(checkpoint: dict[str, Any], trained: bool = True) -> nn.Module:
    return algorithm(checkpoint["algo"]).policy(checkpoint, trained=trained)


def export_run(
    rundir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    evaluate: bool = True,
    fleet_sizes: tuple[int, ...] = (10, 20, 30),
    replicas: int = 4,
    steps: int = 200,
) -> dict[str, Any]:
    """Export RUNDIR's latest checkpoint to ``out`` (.onnx) and write the card next to it."""
    rundir, out = Path(rundir), Path(out)
    checkpoint = torch.load(rundir / "checkpoint.pt", weights_only=False)
    record = json.loads((rundir / "args.json").read_text())
    args = checkpoint["args"]
    spec = get_spec(args["env"]["spec"])
    out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(_policy_of(checkpoint), spec.size, out)
    card: dict[str, Any] = {
        "format": CARD_FORMAT,
        "name": out.stem,
        "onnx": {
            "file": out.name,
            "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
            "opset": OPSET,
            "inputs": {INPUTS[0]: ["B", spec.size, "float32"], INPUTS[1]: ["B", NUM_ACTIONS, "bool"]},
            "outputs": {OUTPUT: ["B", NUM_ACTIONS, "float32"]},
        },
        "observation": {"name": spec.name, "version": spec.version, "size": spec.size},
        "fleet_size": args["env"]["uavs"],
        "actions": list(ACTION_NAMES),
        "algorithm": checkpoint["algo"],
        "hyperparameters": args,
        "training": {
            "env_steps": checkpoint["env_steps"],
            "agent_steps": checkpoint["env_steps"] * args["env"]["uavs"],
            "iterations": checkpoint["iteration"],
            "wall_time_s": round(checkpoint["wall_time_s"], 1),
            "command": " && ".join(record["commands"]),
            "commands": record["commands"],
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "torch": torch.__version__,
        },
        "exported": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    check_card(card)
    path = card_path(out)
    path.write_text(json.dumps(card, indent=2, ensure_ascii=False) + "\n")
    if evaluate:
        card["evaluation"] = evaluate_card(out, checkpoint, fleet_sizes, replicas, steps)
        path.write_text(json.dumps(card, indent=2, ensure_ascii=False) + "\n")
    card["card_file"] = str(path)
    return card


def evaluate_card(
    model: Path, checkpoint: dict[str, Any], fleet_sizes: tuple[int, ...], replicas: int, steps: int
) -> dict[str, Any]:
    """The exported model (through onnxruntime), a freshly initialised actor of the same shape
    (run the same way: its probabilities are the preferences), a random walk over the feasible
    actions and the two reference controllers, on the held-out scenarios with the shield on."""
    from airspace.controllers import greedy, hover_all, policy_controller, random_feasible
    from airspace.scenario import EVAL_SEEDS

    from .evaluate import evaluate

    policy = load_policy(model)
    torch.manual_seed(0)
    untrained = _policy_of(checkpoint, trained=False)

    def untrained_probabilities(obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            flat = untrained(
                torch.from_numpy(obs.reshape(-1, obs.shape[-1])), torch.from_numpy(mask.reshape(-1, 7))
            )
        return flat.numpy().reshape(mask.shape)

    controllers = {
        "policy": policy_controller(policy),
        "untrained": policy_controller(untrained_probabilities),
        "random": random_feasible(0),
        "greedy": greedy,
        "hover": hover_all,
    }
    results = {
        name: evaluate(c, policy.spec, policy.fleet_size, fleet_sizes, EVAL_SEEDS, replicas, steps)
        for name, c in controllers.items()
    }
    return {
        "protocol": (
            f"shield on; paper_scenario(n, seed) (30×30×10 m, 10 buildings, 10 humans) for seed in "
            f"{list(EVAL_SEEDS)}, {replicas} envs each (human motion and later destinations differ), "
            f"{steps} steps; the policy's probabilities are the shield's preferences; means per episode"
        ),
        "seeds": list(EVAL_SEEDS),
        "replicas": replicas,
        "steps": steps,
        "metrics": {
            "reward_per_step": "mean team reward (Eq. 4) per step",
            "arrivals": "arrivals per episode",
            "hf": "25·mean_t(Σ_u P_u^f)/|H| (SPEC.md units)",
            "spatial_entropy": "Eq. 10, raw (the paper's table); _normalised uses P_q/|U|",
            "proposed_conflicts": "unsafe leases the preferred actions would have caused, per episode",
            "executed_conflicts": "unsafe executed leases per episode (0 with the shield)",
            "interventions": "UAV-steps where the shield changed the preferred action, per episode",
            "step_ms": "controller + environment step, per step of the batch",
        },
        "results": results,
        "bars": bars(results),
    }


def bars(results: dict[str, dict[str, dict[str, float]]]) -> dict[str, bool]:
    """The shipped model's acceptance bars, per fleet size: beats greedy on h.f. and team reward,
    0 executed conflicts, fewer shield interventions than an untrained actor."""
    out = {}
    for n, m in results["policy"].items():
        greedy, untrained = results["greedy"][n], results["untrained"][n]
        out[f"beats_greedy_hf_{n}"] = m["hf"] < greedy["hf"]
        out[f"beats_greedy_reward_{n}"] = m["reward_per_step"] > greedy["reward_per_step"]
        out[f"no_executed_conflicts_{n}"] = m["executed_conflicts"] == 0
        out[f"fewer_interventions_than_untrained_{n}"] = m["interventions"] < untrained["interventions"]
    return out


def evaluation_table(card: dict[str, Any]) -> str:
    """The card's evaluation as a Markdown table."""
    ev = card["evaluation"]["results"]
    keys = [
        "reward_per_step",
        "arrivals",
        "hf",
        "spatial_entropy",
        "proposed_conflicts",
        "executed_conflicts",
        "interventions",
    ]
    lines = ["| controller | UAVs | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 2)]
    for name, per_n in ev.items():
        for n, m in per_n.items():
            lines.append(f"| {name} | {n} | " + " | ".join(f"{m[k]:.3f}" for k in keys) + " |")
    return "\n".join(lines)
