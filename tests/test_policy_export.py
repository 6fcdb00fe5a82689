"""ONNX export of freshly initialised actors (nothing is trained): onnxruntime agrees with torch,
the graph has the pinned opset and a dynamic batch axis, and the runtime checks model cards."""

from __future__ import annotations

import numpy as np
import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import pytest
import torch  # noqa: E402  (the train extra; a missing install must fail, not skip)

from airspace.params import ACTION_NAMES  # noqa: E402
from airspace.policy import CARD_FORMAT, ModelCardError, check_card  # noqa: E402
from policy_export.common import Actor, AgentActors  # noqa: E402
from policy_export.export import OPSET, export_onnx  # noqa: E402


def random_batch(rng: np.random.Generator, batch: int, size: int, agents: int):
    obs = rng.normal(0.0, 3.0, size=(batch, size)).astype(np.float32)
    obs[:, 0] = rng.integers(0, agents, size=batch)  # the id feature: slot mod K
    mask = rng.random((batch, 7)) < 0.6
    mask[:, 0] = True  # hover is always feasible
    return obs, mask


@pytest.mark.parametrize("kind", ["shared", "per-agent"])
def test_onnx_agrees_with_torch_on_a_fresh_actor(tmp_path, kind):
    torch.manual_seed(0)
    size, agents = 37, 3
    actor = Actor(size, 64, 2) if kind == "shared" else AgentActors(agents, size, 64, 2)
    actor.eval()
    # non-trivial input statistics, as a trained actor would carry them
    for a in actor.modules():
        if isinstance(a, Actor):
            a.norm.update(torch.randn(500, size) * 2 + 1)
    path = tmp_path / "actor.onnx"
    export_onnx(actor, size, path)

    model = onnx.load(path)
    assert {o.domain: o.version for o in model.opset_import}[""] == OPSET
    batch_dim = model.graph.input[0].type.tensor_type.shape.dim[0]
    assert batch_dim.dim_param and not batch_dim.dim_value  # symbolic: any batch size

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    for batch in (1, 7, 300):
        obs, mask = random_batch(rng, batch, size, agents)
        (got,) = session.run(["probabilities"], {"obs": obs, "action_mask": mask})
        with torch.no_grad():
            want = actor(torch.from_numpy(obs), torch.from_numpy(mask)).numpy()
        assert got.shape == (batch, 7)
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
        assert np.all(got[~mask] == 0) and np.allclose(got.sum(-1), 1, atol=1e-5)


def card(**changes):
    base = {
        "format": CARD_FORMAT,
        "observation": {"name": "pharos-v1", "version": 1, "size": 37},
        "actions": list(ACTION_NAMES),
        "fleet_size": 10,
    }
    return {**base, **changes}


def test_runtime_accepts_a_matching_card():
    check_card(card())


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"observation": {"name": "paper-99", "version": 1, "size": 24}}, "not implemented"),
        ({"observation": {"name": "pharos-v1", "version": 2, "size": 37}}, "version"),
        ({"actions": ["hover", "-x", "+x", "+y", "-y", "+z", "-z"]}, "action order"),
        ({"format": "pharos.model/0"}, "format"),
        ({"fleet_size": 0}, "fleet_size"),
    ],
)
def test_runtime_refuses_a_card_it_does_not_implement(changes, message):
    with pytest.raises(ModelCardError, match=message):
        check_card(card(**changes))


def test_the_runtime_and_the_evaluation_never_import_torch():
    import subprocess
    import sys

    code = (
        "import sys, airspace.policy, policy_export.evaluate, policy_export.cli; "
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
