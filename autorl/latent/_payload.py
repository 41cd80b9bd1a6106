"""The bytes of a CVAE artifact: plain tensors and JSON, never pickled objects.

One ``torch.save`` file holding only what ``torch.load(..., weights_only=True)`` accepts::

    {"format": "autorl-cvae", "schema": 1,
     "encoder": {name: Tensor}, "decoder": {name: Tensor},      # d3rlpy state_dicts
     "history": {"recon": Tensor[float32], "kl": Tensor[float32]},  # every update
     "architecture": "<canonical JSON>", "metadata": "<canonical JSON>"}

The registry records the payload's sha256 and :func:`decode_artifact` is only ever given
bytes whose checksum matched, so a corrupt file is reported, never half-loaded.
"""

from __future__ import annotations

import hashlib
import io
import json
from typing import Any

import numpy as np

from autorl._fs import canonical_json
from autorl.errors import ArtifactError, AutorlError
from autorl.latent._artifact import CVAEArchitecture, CVAEArtifact

__all__ = [
    "PAYLOAD_FORMAT",
    "PAYLOAD_SCHEMA_VERSION",
    "decode_artifact",
    "encode_artifact",
    "load_weights_only",
    "sha256_bytes",
]

PAYLOAD_FORMAT = "autorl-cvae"
PAYLOAD_SCHEMA_VERSION = 1


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def encode_artifact(artifact: CVAEArtifact) -> bytes:
    """Serialise ``artifact`` (weights as contiguous CPU tensors, metadata as JSON)."""
    import torch

    def plain(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {str(k): v.detach().to("cpu").contiguous().clone() for k, v in state.items()}

    history: dict[str, torch.Tensor] = {}
    if artifact.recon_history is not None:
        history["recon"] = torch.from_numpy(np.ascontiguousarray(artifact.recon_history, dtype=np.float32))
    if artifact.kl_history is not None:
        history["kl"] = torch.from_numpy(np.ascontiguousarray(artifact.kl_history, dtype=np.float32))
    obj = {
        "format": PAYLOAD_FORMAT,
        "schema": PAYLOAD_SCHEMA_VERSION,
        "key": artifact.key,
        "encoder": plain(artifact.encoder_state),
        "decoder": plain(artifact.decoder_state),
        "history": history,
        "architecture": canonical_json(artifact.architecture.to_dict()),
        "metadata": canonical_json(artifact.metadata),
    }
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def load_weights_only(
    data: bytes,
    *,
    source: str,
    what: str,
    error: type[AutorlError],
    map_location: Any = "cpu",
) -> Any:
    """``torch.load(..., weights_only=True)`` of ``data``, with one-line typed errors.

    ``weights_only=True`` is passed explicitly, so ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1``
    cannot turn it off: a pickle that would build any object other than tensors and plain
    containers is refused before anything of it runs. The policy stage loads its checkpoints
    through this function too.

    Raises:
        error: ``"{source}: not a weights-only {what} (…)"`` when the file holds other objects,
            ``"{source}: unreadable {what} (…)"`` when it is no torch file at all.
    """
    import pickle
    import warnings

    import torch

    try:
        with warnings.catch_warnings():
            # a crafted file's pickle protocol is not worth a warning on top of the error
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            return torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only load failed" in str(exc).lower():
            raise error(f"{source}: not a weights-only {what} ({_refusal_reason(exc)})") from None
        raise error(f"{source}: unreadable {what} ({type(exc).__name__}: {_first_line(exc)})") from None
    except Exception as exc:
        raise error(f"{source}: unreadable {what} ({type(exc).__name__}: {_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    lines = [x.strip() for x in str(exc).splitlines() if x.strip()]
    return lines[0] if lines else type(exc).__name__


def _refusal_reason(exc: BaseException) -> str:
    """The part of torch's weights-only refusal that says what was refused (one line).

    Torch's message also suggests loading with ``weights_only=False``; we never repeat that.
    """
    for raw in str(exc).splitlines():
        line = raw.strip()
        if not line or line.lower().startswith(("weights only load failed", "check the documentation")):
            continue
        line = line.split("WeightsUnpickler error:", 1)[-1].strip()
        if line:
            return line.rstrip(".")
    return "objects other than tensors"


def decode_artifact(data: bytes, *, expected_key: str | None = None, source: str = "<bytes>") -> CVAEArtifact:
    """Inverse of :func:`encode_artifact` (``weights_only=True``: no code runs on load).

    Raises:
        ArtifactError: the bytes are not an autorl CVAE payload, use another schema, or
            belong to another key.
    """
    import torch

    obj: Any = load_weights_only(data, source=source, what="CVAE payload", error=ArtifactError)
    if not isinstance(obj, dict) or obj.get("format") != PAYLOAD_FORMAT:
        raise ArtifactError(f"{source}: not an autorl CVAE payload")
    if obj.get("schema") != PAYLOAD_SCHEMA_VERSION:
        raise ArtifactError(
            f"{source}: CVAE payload schema {obj.get('schema')!r} is not supported (expected {PAYLOAD_SCHEMA_VERSION})"
        )
    key = str(obj.get("key", ""))
    if expected_key is not None and key != expected_key:
        raise ArtifactError(f"{source}: payload belongs to key {key[:12]}…, not {expected_key[:12]}…")
    try:
        architecture = CVAEArchitecture.from_dict(json.loads(obj["architecture"]))
        metadata = json.loads(obj["metadata"])
        encoder = dict(obj["encoder"])
        decoder = dict(obj["decoder"])
        history = dict(obj.get("history", {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{source}: malformed CVAE payload ({exc})") from None
    if not all(isinstance(v, torch.Tensor) for v in (*encoder.values(), *decoder.values())):
        raise ArtifactError(f"{source}: malformed CVAE payload (non-tensor weights)")
    recon = history.get("recon")
    kl = history.get("kl")
    return CVAEArtifact(
        key=key,
        architecture=architecture,
        encoder_state=encoder,
        decoder_state=decoder,
        metadata=metadata,
        recon_history=recon.numpy() if isinstance(recon, torch.Tensor) else None,
        kl_history=kl.numpy() if isinstance(kl, torch.Tensor) else None,
    )
