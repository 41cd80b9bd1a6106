"""The artifact payload (autorl.latent._payload): plain tensors that round-trip."""

from __future__ import annotations

import numpy as np
import torch

from autorl.data import OfflineDataset
from autorl.latent import CVAEConfig, fit_cvae
from autorl.latent._payload import decode_artifact, encode_artifact
from tests.latent.latent_helpers import TINY, same_weights


def test_payload_roundtrip_is_plain_tensors(ds: OfflineDataset) -> None:
    art = fit_cvae(ds, CVAEConfig(fixed_steps=5, **TINY), progress=False)
    data = encode_artifact(art)
    # loadable with weights_only=True: no pickled objects inside
    import io

    obj = torch.load(io.BytesIO(data), weights_only=True)
    assert set(obj) >= {"encoder", "decoder", "metadata", "architecture", "history"}
    back = decode_artifact(data, expected_key=art.key)
    assert same_weights(art, back)
    assert back.architecture == art.architecture
    assert back.metadata == art.metadata
    assert back.recon_history is not None and art.recon_history is not None
    np.testing.assert_array_equal(back.recon_history, art.recon_history)
