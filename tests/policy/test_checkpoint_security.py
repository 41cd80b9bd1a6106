"""Nothing executes from a checkpoint: ``model.pt`` is read weights-only, whatever the environment says.

The crafted ``model.pt`` is a torch file whose pickle calls ``os.system`` on load; the test
first proves that an unsafe ``torch.load`` would run it (the marker appears), then that
``load_policy`` and ``autorl evaluate`` refuse it with one line naming the file, with and
without ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` (which only overrides a ``torch.load`` call
that does not pass ``weights_only`` -- d3rlpy's own ``Checkpointer.load`` is such a call).
"""

from __future__ import annotations

import io
import os
import shlex
import zipfile
from pathlib import Path
from typing import Any

import pytest
import torch
from typer.testing import CliRunner

from autorl.cli import app
from autorl.data import OfflineDataset
from autorl.errors import TrainingError
from autorl.latent._artifact import CVAEArtifact
from autorl.policy import CHECKPOINT_NAME, PolicyConfig, load_policy, train_policy


class _RunsCode:
    """Unpickling this runs a shell command (what an attacker's ``model.pt`` would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def _evil_model_pt(marker: Path) -> bytes:
    buf = io.BytesIO()
    torch.save({"policy": _RunsCode(marker), "q_funcs": {}}, buf)
    return buf.getvalue()


@pytest.fixture
def crafted_checkpoint(
    tmp_path: Path, reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> tuple[Path, Path]:
    """A real checkpoint's ``policy.json`` with a code-running ``model.pt``; and the marker path."""
    run = train_policy(
        reach_dataset, latent=artifact, steps=2, config=small_config, final_eval=False, out_dir=tmp_path / "run"
    )
    assert run.checkpoint is not None
    with zipfile.ZipFile(run.checkpoint) as zf:
        policy_json = zf.read("policy.json")
    marker = tmp_path / "pwned"
    crafted = tmp_path / "crafted" / CHECKPOINT_NAME
    crafted.parent.mkdir()
    with zipfile.ZipFile(crafted, "w") as zf:
        zf.writestr("policy.json", policy_json)
        zf.writestr("model.pt", _evil_model_pt(marker))
    return crafted, marker


def test_the_crafted_model_pt_would_run_code_if_unpickled(tmp_path: Path) -> None:
    marker = tmp_path / "proof"
    torch.load(io.BytesIO(_evil_model_pt(marker)), weights_only=False)
    assert marker.exists()  # so the tests below would see the marker if anything unpickled it


@pytest.mark.parametrize("force_no_weights_only", [False, True])
def test_load_policy_refuses_a_crafted_checkpoint(
    crafted_checkpoint: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch, force_no_weights_only: bool
) -> None:
    crafted, marker = crafted_checkpoint
    if force_no_weights_only:
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    with pytest.raises(TrainingError) as info:
        load_policy(crafted)
    message = str(info.value)
    assert message.startswith(f"{crafted}: model.pt: not a weights-only checkpoint (")
    assert "posix.system" in message and "\n" not in message
    assert "weights_only` set to `False" not in message  # torch's advice is not repeated
    assert not marker.exists()


@pytest.mark.parametrize("force_no_weights_only", [False, True])
def test_autorl_evaluate_refuses_a_crafted_checkpoint_in_one_line(
    crafted_checkpoint: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch, force_no_weights_only: bool
) -> None:
    crafted, marker = crafted_checkpoint
    if force_no_weights_only:
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    res = CliRunner().invoke(app, ["evaluate", str(crafted), "--seeds", "1", "--episodes", "1"])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert f"{crafted}: model.pt: not a weights-only checkpoint" in lines[0]
    assert "Traceback" not in res.output
    assert not marker.exists()


def test_a_genuine_checkpoint_still_loads_under_the_override(
    tmp_path: Path,
    reach_dataset: OfflineDataset,
    artifact: CVAEArtifact,
    small_config: PolicyConfig,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The own loader mirrors d3rlpy's key layout: weights and optimiser states come back."""
    run = train_policy(
        reach_dataset, latent=artifact, steps=3, config=small_config, final_eval=False, out_dir=tmp_path / "ok"
    )
    assert run.checkpoint is not None
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    policy = load_policy(run.checkpoint)
    with zipfile.ZipFile(run.checkpoint) as zf:
        saved = torch.load(io.BytesIO(zf.read("model.pt")), weights_only=True)
    assert set(saved) == set(policy.learner.algo.impl.modules.create_checkpointer("cpu:0").modules)
    got = policy.learner.actor_critic_state()
    for name in ("policy", "q_funcs"):
        for key, value in saved[name].items():
            assert torch.equal(got[name][key], value), f"{name}.{key}"
    critic_optim = policy.learner.algo.impl.modules.critic_optim.optim.state_dict()
    assert critic_optim["state"], "optimiser state was not restored"
    assert critic_optim["state"].keys() == saved["critic_optim"]["optim"]["state"].keys()
    assert not policy.learner.vae_parameters_trainable()


def test_a_checkpoint_that_is_not_a_dict_of_states_is_a_typed_error(tmp_path: Path, crafted_checkpoint: Any) -> None:
    crafted, _ = crafted_checkpoint
    other = tmp_path / "list" / CHECKPOINT_NAME
    other.parent.mkdir()
    with zipfile.ZipFile(crafted) as src, zipfile.ZipFile(other, "w") as zf:
        zf.writestr("policy.json", src.read("policy.json"))
        buf = io.BytesIO()
        torch.save([torch.zeros(2)], buf)
        zf.writestr("model.pt", buf.getvalue())
    with pytest.raises(TrainingError, match=r"model\.pt: not a d3rlpy checkpoint \(a list, not a dict\)"):
        load_policy(other)
    with zipfile.ZipFile(crafted) as src, zipfile.ZipFile(tmp_path / "junk.zip", "w") as zf:
        zf.writestr("policy.json", src.read("policy.json"))
        zf.writestr("model.pt", buf.getvalue()[:100])  # a truncated torch file
    with pytest.raises(TrainingError, match=r"model\.pt: unreadable checkpoint \(\w+: "):
        load_policy(tmp_path / "junk.zip")
