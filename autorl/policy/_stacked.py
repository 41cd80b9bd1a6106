"""Stacked MLPs: M networks of one shape as flat parameter rows and batched matmuls.

The layout side of :class:`~autorl.policy.BatchedPLAS`: where each parameter of d3rlpy's
``VectorEncoder`` + ``_fc`` networks (actor, critics, VAE decoder) lives in a member's flat
buffer row (:func:`mlp_layout`), views of each layer over M rows (:func:`flat_views`), the
forward pass of M such networks at once (:func:`stacked_mlp`: one ``baddbmm`` per layer), and
conversion to and from d3rlpy ``state_dict`` s (:func:`write_state`; weights are stored
transposed, ``(fan_in, fan_out)``, so that ``x @ W`` needs no transpose).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

__all__ = [
    "StackedLinear",
    "activation_fn",
    "flat_views",
    "layout_size",
    "mlp_layout",
    "stacked_mlp",
    "torch_cat",
    "write_state",
]


# -- layouts: where each d3rlpy parameter lives in a member's flat buffer -----------------------
@dataclass(frozen=True)
class StackedLinear:
    key: str
    """d3rlpy ``state_dict`` prefix of the ``nn.Linear``."""
    fan_in: int
    fan_out: int
    offset: int
    """Start of the weight (stored transposed, ``(fan_in, fan_out)``) in the flat buffer."""
    norm_key: str | None = None
    """``nn.LayerNorm`` after the activation (critics with ``critic_layer_norm``)."""

    @property
    def weight_size(self) -> int:
        return self.fan_in * self.fan_out

    @property
    def bias_offset(self) -> int:
        return self.offset + self.weight_size

    @property
    def norm_offset(self) -> int:
        return self.bias_offset + self.fan_out

    @property
    def end(self) -> int:
        return self.norm_offset + (2 * self.fan_out if self.norm_key else 0)


def mlp_layout(
    in_size: int, hidden: Sequence[int], out_size: int, *, encoder: str, layer_norm: bool
) -> list[StackedLinear]:
    """d3rlpy's ``VectorEncoder`` layers (Linear → activation → [LayerNorm]) then ``_fc``."""
    layers: list[StackedLinear] = []
    offset, fan_in, index = 0, in_size, 0
    stride = 3 if layer_norm else 2  # positions in the encoder's nn.Sequential
    for h in hidden:
        norm = f"{encoder}._layers.{index + 2}" if layer_norm else None
        layer = StackedLinear(f"{encoder}._layers.{index}", fan_in, h, offset, norm)
        layers.append(layer)
        offset, fan_in, index = layer.end, h, index + stride
    layers.append(StackedLinear("_fc", fan_in, out_size, offset))
    return layers


def layout_size(layout: Sequence[StackedLinear]) -> int:
    return layout[-1].end


def flat_views(flat: torch.Tensor, layout: Sequence[StackedLinear]) -> list[torch.Tensor]:
    views = []
    m = flat.shape[0]
    for layer in layout:
        views.append(flat[:, layer.offset : layer.bias_offset].view(m, layer.fan_in, layer.fan_out))
        views.append(flat[:, layer.bias_offset : layer.norm_offset].view(m, 1, layer.fan_out))
        if layer.norm_key:
            n = layer.norm_offset
            views.append(flat[:, n : n + layer.fan_out].view(m, 1, layer.fan_out))
            views.append(flat[:, n + layer.fan_out : layer.end].view(m, 1, layer.fan_out))
    return views


def write_state(row: torch.Tensor, layout: Sequence[StackedLinear], sd: dict[str, Any], prefix: str) -> None:
    import torch

    def get(key: str) -> torch.Tensor:
        return torch.as_tensor(sd[prefix + key]).to(row.device, torch.float32)

    for layer in layout:
        row[layer.offset : layer.bias_offset] = get(f"{layer.key}.weight").t().reshape(-1)
        row[layer.bias_offset : layer.norm_offset] = get(f"{layer.key}.bias")
        if layer.norm_key:
            row[layer.norm_offset : layer.norm_offset + layer.fan_out] = get(f"{layer.norm_key}.weight")
            row[layer.norm_offset + layer.fan_out : layer.end] = get(f"{layer.norm_key}.bias")


def activation_fn(x: torch.Tensor, a: str) -> torch.Tensor:
    import torch.nn.functional as F

    if a == "none":
        return x
    if a == "relu":
        return F.relu(x)
    if a == "tanh":
        return x.tanh()
    if a == "swish":
        return x * x.sigmoid()
    return F.gelu(x)


def stacked_mlp(
    params: Sequence[torch.Tensor], layout: Sequence[StackedLinear], x: torch.Tensor, activation: str
) -> torch.Tensor:
    """``x`` (M, B, in) through M stacked MLPs given as per-layer views (see :func:`flat_views`)."""
    import torch
    import torch.nn.functional as F

    last = len(layout) - 1
    i = 0
    for j, layer in enumerate(layout):
        x = torch.baddbmm(params[i + 1], x, params[i])
        i += 2
        if j < last:
            x = activation_fn(x, activation)
            if layer.norm_key:
                x = F.layer_norm(x, (layer.fan_out,)) * params[i] + params[i + 1]
                i += 2
    return x


def torch_cat(states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    import torch

    return torch.cat([states, actions.to(states.dtype)], dim=-1)
