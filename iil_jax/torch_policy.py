"""PyTorch copies of iil_jax's deployable actors; `python -m iil_jax.export` writes this file
into an export directory as ``policy.py``.

It imports only torch and the standard library, so a robot stack without JAX can run it::

    import policy                                  # the policy.py of the export directory
    pi = policy.load("policy_dir")                 # reads policy.json and the weights
    chunk = pi(obs, noise)                         # [N, chunk_length * 7] in [-1, 1]

``obs`` is a dict of tensors laid out as the environment gives them: ``state`` ``float32[N, S]``
or cameras ``uint8[N, H, W, 3]`` (NHWC, as in JAX) plus ``proprio`` ``float32[N, 18]``; extra
keys are ignored. ``noise`` is the standard-normal input of the JAX actor (``[N, noise_dim]``):
pass the same tensor to both and the actions agree to float32 rounding. ``noise=None`` draws it
with torch's generator for flow policies and gives the deterministic mean for SAC.

Module and parameter names mirror the Flax parameter tree (``Dense_0``, ``BasicBlock_1``, ...),
so the exporter maps weights by name: Dense ``kernel [in, out]`` -> ``weight [out, in]``, Conv
``kernel [kh, kw, in, out]`` -> ``weight [out, in, kh, kw]``, norm ``scale`` -> ``weight``.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

Obs = Mapping[str, torch.Tensor]

# Flax's gelu is the tanh approximation (jax.nn.gelu's default), not the exact erf form.
ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "gelu": lambda x: F.gelu(x, approximate="tanh"),
    "relu": F.relu,
    "tanh": torch.tanh,
    "swish": F.silu,
    "elu": F.elu,
}
FLAX_NORM_EPS = 1e-6  # flax LayerNorm / GroupNorm default; torch's own default is 1e-5


class MLP(nn.Module):
    """Linear -> [LayerNorm] -> activation per hidden layer, then an optional linear output.

    ``[..., in_dim]`` -> ``[..., out_dim]`` (or ``[..., hidden_dims[-1]]`` without output).
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dims: Sequence[int],
        out_dim: int | None,
        activation: str,
        layer_norm: bool,
    ):
        super().__init__()
        self.act = ACTIVATIONS[activation]
        self.layer_norm = layer_norm
        self.num_hidden = len(hidden_dims)
        self.has_output = out_dim is not None
        dims = [in_dim, *hidden_dims]
        for i in range(self.num_hidden):
            self.add_module(f"Dense_{i}", nn.Linear(dims[i], dims[i + 1]))
            if layer_norm:
                self.add_module(f"LayerNorm_{i}", nn.LayerNorm(dims[i + 1], eps=FLAX_NORM_EPS))
        if out_dim is not None:
            self.add_module(f"Dense_{self.num_hidden}", nn.Linear(dims[-1], out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i in range(self.num_hidden):
            x = getattr(self, f"Dense_{i}")(x)
            if self.layer_norm:
                x = getattr(self, f"LayerNorm_{i}")(x)
            x = self.act(x)
        if self.has_output:
            x = getattr(self, f"Dense_{self.num_hidden}")(x)
        return x


# ----------------------------------------------------------------------------------------------
# Pixel encoder (NCHW inside; the caller's images are NHWC like the JAX observations)
# ----------------------------------------------------------------------------------------------


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """XLA's 'SAME' padding ``(low, high)`` of one spatial axis. For an even input and stride 2
    it is ``(k // 2 - 1, k // 2)``: asymmetric, which torch's symmetric ``padding=`` cannot say."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def same_output(size: int, stride: int) -> int:
    return -(-size // stride)


class Conv(nn.Conv2d):
    """Bias-free conv with Flax padding: ``'SAME'`` or explicit ``((top, bottom), (left, right))``.

    ``[N, C_in, H, W]`` -> ``[N, C_out, H', W']``.
    """

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int, padding: Any = "SAME"):
        super().__init__(c_in, c_out, kernel, stride=stride, padding=0, bias=False)
        self.flax_padding = padding

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, s = self.kernel_size[0], self.stride[0]
        if self.flax_padding == "SAME":
            (top, bottom), (left, right) = (same_padding(n, k, s) for n in x.shape[-2:])
        else:
            (top, bottom), (left, right) = self.flax_padding
        return super().forward(F.pad(x, (left, right, top, bottom)))


def max_pool_same(x: torch.Tensor, window: int, stride: int) -> torch.Tensor:
    """``flax.linen.max_pool(..., padding='SAME')``: pads with -inf, so padding never wins."""
    (top, bottom), (left, right) = (same_padding(n, window, stride) for n in x.shape[-2:])
    x = F.pad(x, (left, right, top, bottom), value=-math.inf)
    return F.max_pool2d(x, window, stride)


class BasicBlock(nn.Module):
    """ResNet v1 basic block with GroupNorm; a 1x1 projection skip when the shape changes."""

    def __init__(self, c_in: int, width: int, stride: int, groups: int):
        super().__init__()
        self.Conv_0 = Conv(c_in, width, 3, stride)
        self.GroupNorm_0 = nn.GroupNorm(groups, width, eps=FLAX_NORM_EPS)
        self.Conv_1 = Conv(width, width, 3, 1)
        self.GroupNorm_1 = nn.GroupNorm(groups, width, eps=FLAX_NORM_EPS)
        self.project = c_in != width or stride != 1
        if self.project:
            self.Conv_2 = Conv(c_in, width, 1, stride)
            self.GroupNorm_2 = nn.GroupNorm(groups, width, eps=FLAX_NORM_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.GroupNorm_0(self.Conv_0(x)))
        y = self.GroupNorm_1(self.Conv_1(y))
        residual = self.GroupNorm_2(self.Conv_2(x)) if self.project else x
        return F.relu(y + residual)


class ResNet10(nn.Module):
    """7x7/2 stem, 3x3/2 SAME max-pool, one basic block per stage.

    ``uint8[N, H, W, 3]`` (NHWC) -> ``float32[N, C, H', W']`` (NCHW).
    """

    def __init__(self, stem_width: int, stage_widths: Sequence[int], norm_groups: int):
        super().__init__()
        self.Conv_0 = Conv(3, stem_width, 7, 2, padding=((3, 3), (3, 3)))
        self.GroupNorm_0 = nn.GroupNorm(norm_groups, stem_width, eps=FLAX_NORM_EPS)
        self.num_blocks = len(stage_widths)
        c_in = stem_width
        for i, width in enumerate(stage_widths):
            block = BasicBlock(c_in, width, 1 if i == 0 else 2, norm_groups)
            self.add_module(f"BasicBlock_{i}", block)
            c_in = width

    @staticmethod
    def output_size(size: int, num_blocks: int) -> int:
        """Spatial size of the feature map for an input side of ``size`` pixels."""
        size = (size + 6 - 7) // 2 + 1  # stem, explicit padding 3
        size = same_output(size, 2)  # max-pool
        for _ in range(1, num_blocks):
            size = same_output(size, 2)
        return size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.to(torch.float32) / 255.0 - 0.5
        x = x.permute(0, 3, 1, 2)
        x = F.relu(self.GroupNorm_0(self.Conv_0(x)))
        x = max_pool_same(x, 3, 2)
        for i in range(self.num_blocks):
            x = getattr(self, f"BasicBlock_{i}")(x)
        return x


class SpatialLearnedEmbeddings(nn.Module):
    """``[N, C, H, W]`` -> ``[N, C * F]``, ``out[n, c, f] = sum_hw x[n, c, h, w] k[h, w, c, f]``.

    The kernel keeps the Flax layout ``[H, W, C, F]``.
    """

    def __init__(self, height: int, width: int, channels: int, num_features: int):
        super().__init__()
        self.kernel = nn.Parameter(torch.zeros(height, width, channels, num_features))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        out = torch.einsum("nchw,hwcf->ncf", features, self.kernel)
        return out.reshape(features.shape[0], -1)


class PixelEncoder(nn.Module):
    """Cameras through one shared ResNet-10, per-camera spatial embedding, Linear, LayerNorm,
    tanh, then fused with proprioception by a LayerNorm GELU MLP -> ``[N, fusion_dims[-1]]``."""

    def __init__(self, spec: Mapping[str, Any]):
        super().__init__()
        self.image_keys = list(spec["image_keys"])
        self.proprio_key = spec["proprio_key"]
        self.proprio_dim = int(spec["proprio_dim"])
        widths = list(spec["stage_widths"])
        self.backbone = ResNet10(spec["stem_width"], widths, spec["norm_groups"])
        height, width = spec["image_shape"][:2]
        fh = ResNet10.output_size(height, len(widths))
        fw = ResNet10.output_size(width, len(widths))
        feat = spec["spatial_features"]
        for key in self.image_keys:
            spatial = SpatialLearnedEmbeddings(fh, fw, widths[-1], feat)
            self.add_module(f"spatial_{key}", spatial)
            self.add_module(f"proj_{key}", nn.Linear(widths[-1] * feat, spec["bottleneck_dim"]))
            self.add_module(f"norm_{key}", nn.LayerNorm(spec["bottleneck_dim"], eps=FLAX_NORM_EPS))
        fused = len(self.image_keys) * spec["bottleneck_dim"] + self.proprio_dim
        self.fusion = MLP(fused, spec["fusion_dims"], None, "gelu", True)

    def forward(self, obs: Obs) -> torch.Tensor:
        n = obs[self.image_keys[0]].shape[0]
        images = torch.cat([obs[k] for k in self.image_keys], dim=0)  # [K*N, H, W, 3]
        feature_maps = torch.split(self.backbone(images), n, dim=0)
        embeddings = []
        for key, fmap in zip(self.image_keys, feature_maps, strict=True):
            emb = getattr(self, f"proj_{key}")(getattr(self, f"spatial_{key}")(fmap))
            embeddings.append(torch.tanh(getattr(self, f"norm_{key}")(emb)))
        if self.proprio_dim:
            embeddings.append(obs[self.proprio_key].to(torch.float32))
        return self.fusion(torch.cat(embeddings, dim=-1))


class ObsEncoder(nn.Module):
    """``obs['state']`` as is (state mode) or the pixel encoder -> ``[N, feature_dim]``."""

    def __init__(self, spec: Mapping[str, Any]):
        super().__init__()
        self.mode = spec["mode"]
        if self.mode == "pixels":
            self.pixels = PixelEncoder(spec)
            self.feature_dim = int(spec["fusion_dims"][-1])
        else:
            self.state_key = spec["state_key"]
            self.feature_dim = int(spec["state_dim"])

    def forward(self, obs: Obs) -> torch.Tensor:
        if self.mode == "pixels":
            return self.pixels(obs)
        return obs[self.state_key].to(torch.float32)


# ----------------------------------------------------------------------------------------------
# Actor heads
# ----------------------------------------------------------------------------------------------


class OneStepPolicy(nn.Module):
    """QC-FQL student ``mu(s, z)``: obs, ``z [N, D]`` -> ``clip(mu, -1, 1) [N, D]``."""

    def __init__(self, encoder: Mapping[str, Any], net: Mapping[str, Any]):
        super().__init__()
        self.obs_encoder = ObsEncoder(encoder)
        in_dim = self.obs_encoder.feature_dim + net["out_dim"]
        self.MLP_0 = MLP(
            in_dim, net["hidden_dims"], net["out_dim"], net["activation"], net["layer_norm"]
        )

    def forward(self, obs: Obs, z: torch.Tensor) -> torch.Tensor:
        features = self.obs_encoder(obs)
        return torch.clamp(self.MLP_0(torch.cat([features, z], dim=-1)), -1.0, 1.0)


class FlowField(nn.Module):
    """QC-FQL teacher: velocity ``v(s, x, t)``, sampled by ``flow_steps`` Euler steps from
    ``noise [N, D]`` at t = 0 to t = 1 (t_i = i / steps), then clipped -> ``[N, D]``."""

    def __init__(self, encoder: Mapping[str, Any], net: Mapping[str, Any]):
        super().__init__()
        self.obs_encoder = ObsEncoder(encoder)
        self.flow_steps = int(net["flow_steps"])
        in_dim = self.obs_encoder.feature_dim + net["out_dim"] + 1
        self.mlp = MLP(
            in_dim, net["hidden_dims"], net["out_dim"], net["activation"], net["layer_norm"]
        )

    def forward(self, obs: Obs, noise: torch.Tensor) -> torch.Tensor:
        features = self.obs_encoder(obs)  # once, not once per Euler step
        x = noise
        for i in range(self.flow_steps):
            # float32 i / steps, as the JAX sampler computes it
            t = torch.full((x.shape[0], 1), float(i), dtype=torch.float32) / self.flow_steps
            x = x + self.mlp(torch.cat([features, x, t], dim=-1)) / self.flow_steps
        return torch.clamp(x, -1.0, 1.0)


class GaussianPolicy(nn.Module):
    """SAC actor: obs -> ``tanh(mean)`` (``noise=None``) or ``tanh(mean + std * noise)``."""

    def __init__(self, encoder: Mapping[str, Any], net: Mapping[str, Any]):
        super().__init__()
        self.obs_encoder = ObsEncoder(encoder)
        hidden = net["hidden_dims"]
        self.MLP_0 = MLP(
            self.obs_encoder.feature_dim, hidden, None, net["activation"], net["layer_norm"]
        )
        self.mean = nn.Linear(hidden[-1], net["out_dim"])
        self.log_std = nn.Linear(hidden[-1], net["out_dim"])
        self.log_std_min = float(net["log_std_min"])
        self.log_std_max = float(net["log_std_max"])

    def distribution(self, obs: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh ``(mean, log_std)``, each ``[N, A]``, log_std softly kept in its bounds."""
        hidden = self.MLP_0(self.obs_encoder(obs))
        log_std = self.log_std(hidden)
        log_std = self.log_std_max - F.softplus(self.log_std_max - log_std)
        log_std = self.log_std_min + F.softplus(log_std - self.log_std_min)
        return self.mean(hidden), log_std

    def forward(self, obs: Obs, noise: torch.Tensor | None = None) -> torch.Tensor:
        mean, log_std = self.distribution(obs)
        if noise is None:
            return torch.tanh(mean)
        return torch.tanh(mean + torch.exp(log_std) * noise)


HEADS = {"one_step": OneStepPolicy, "flow": FlowField, "gaussian": GaussianPolicy}


class Policy(nn.Module):
    """The exported actor(s) of one agent, built from the ``policy.json`` of an export.

    ``forward(obs, noise=None)`` runs the network named by ``spec['act_with']`` (the one the
    JAX agent's ``sample_actions`` uses): ``[N, noise_dim]`` noise in, ``[N, action_dim *
    chunk_length]`` actions in [-1, 1] out, time-major (step 0's 7 numbers first).
    """

    def __init__(self, spec: Mapping[str, Any]):
        super().__init__()
        self.spec = dict(spec)
        self.act_with = spec["act_with"]
        self.noise_dim = int(spec["noise_dim"])
        self.chunk_length = int(spec["action"]["chunk_length"])
        self.action_dim = int(spec["action"]["dim"])
        for name, net in spec["networks"].items():
            self.add_module(name, HEADS[net["type"]](spec["encoder"], net))

    def forward(self, obs: Obs, noise: torch.Tensor | None = None) -> torch.Tensor:
        net = getattr(self, self.act_with)
        if noise is None and not isinstance(net, GaussianPolicy):
            batch = next(iter(obs.values())).shape[0]
            noise = torch.randn(batch, self.noise_dim)
        return net(obs, noise)

    def chunk(self, actions: torch.Tensor) -> torch.Tensor:
        """``[N, chunk_length * action_dim]`` -> ``[N, chunk_length, action_dim]``."""
        return actions.reshape(actions.shape[0], self.chunk_length, self.action_dim)


def read_safetensors(path: str | Path) -> dict[str, torch.Tensor]:
    """float32 tensors of a safetensors file, read with torch alone (8-byte little-endian header
    size, a JSON header of dtype / shape / byte offsets, then the raw data)."""
    data = Path(path).read_bytes()
    (header_size,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + header_size])
    header.pop("__metadata__", None)
    start_of_data = 8 + header_size
    tensors = {}
    for name, entry in header.items():
        if entry["dtype"] != "F32":
            raise ValueError(f"{path}: tensor {name} is {entry['dtype']}, expected F32")
        begin, end = entry["data_offsets"]
        raw = bytearray(data[start_of_data + begin : start_of_data + end])
        flat = torch.frombuffer(raw, dtype=torch.float32) if raw else torch.zeros(0)
        tensors[name] = flat.reshape(entry["shape"])
    return tensors


def load(directory: str | Path) -> Policy:
    """The policy of an export directory, weights loaded, in eval mode."""
    directory = Path(directory)
    spec = json.loads((directory / "policy.json").read_text())
    policy = Policy(spec)
    weights = directory / spec["weights"]
    if weights.suffix == ".safetensors":
        state = read_safetensors(weights)
    else:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    policy.load_state_dict(state, strict=True)
    return policy.eval()
