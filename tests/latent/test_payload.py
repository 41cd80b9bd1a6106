"""The artifact payload (autorl.latent._payload): plain tensors that round-trip."""

from __future__ import annotations

import io
import os
import shlex
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from autorl.data import OfflineDataset
from autorl.errors import ArtifactError
from autorl.latent import CVAEConfig, fit_cvae
from autorl.latent._payload import decode_artifact, encode_artifact
from tests.latent.latent_helpers import TINY, same_weights


def test_payload_roundtrip_is_plain_tensors(ds: OfflineDataset) -> None:
    art = fit_cvae(ds, CVAEConfig(fixed_steps=5, **TINY), progress=False)
    data = encode_artifact(art)
    # loadable with weights_only=True: no pickled objects inside
    obj = torch.load(io.BytesIO(data), weights_only=True)
    assert set(obj) >= {"encoder", "decoder", "metadata", "architecture", "history"}
    back = decode_artifact(data, expected_key=art.key)
    assert same_weights(art, back)
    assert back.architecture == art.architecture
    assert back.metadata == art.metadata
    assert back.recon_history is not None and art.recon_history is not None
    np.testing.assert_array_equal(back.recon_history, art.recon_history)


class _RunsCode:
    """Unpickling this runs a shell command (what an attacker's payload would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


@pytest.mark.parametrize("force_no_weights_only", [False, True])
def test_a_payload_that_would_run_code_is_refused_before_it_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, force_no_weights_only: bool
) -> None:
    marker = tmp_path / "pwned"
    buf = io.BytesIO()
    torch.save({"format": "autorl-cvae", "schema": 1, "encoder": _RunsCode(marker)}, buf)
    if force_no_weights_only:
        # only overrides torch.load calls that do not pass weights_only themselves
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    with pytest.raises(ArtifactError) as info:
        decode_artifact(buf.getvalue(), source="store/abc.pt")
    message = str(info.value)
    assert message.startswith("store/abc.pt: not a weights-only CVAE payload (")
    assert "posix.system" in message and "\n" not in message
    assert not marker.exists()
    torch.load(io.BytesIO(buf.getvalue()), weights_only=False)  # the payload is real: unpickled, it runs
    assert marker.exists()


def test_bytes_that_are_no_torch_file_are_unreadable() -> None:
    with pytest.raises(ArtifactError, match=r"^x: unreadable CVAE payload \(\w+: [^\n]+\)$"):
        decode_artifact(b"PK\x03\x04 truncated zip", source="x")
