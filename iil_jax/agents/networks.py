"""Flax Linen building blocks shared by the learners.

Everything here is randomly initialised. The paper's ResNet-10 (as in HIL-SERL) starts from
ImageNet weights, but the MJX trainer runs on machines that cannot reach the internet, so no
pretrained weights are fetched; the backbone is trained together with the agent, from scratch
or from an encoder pretrained on this project's own frames (`EncoderConfig.init_from`), or kept
as that file gave it (`EncoderConfig.freeze_backbone`).

Observations are dict pytrees. State mode: ``{'state': float32[N, obs_dim]}``. Pixel mode:
``{'proprio': float32[N, 18], 'wrist': uint8[N, H, W, 3], 'side': uint8[N, H, W, 3]}``.
:class:`ObsEncoder` picks the right path from the keys present, so one agent code path serves both.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "gelu": nn.gelu,
    "relu": nn.relu,
    "tanh": nn.tanh,
    "swish": nn.swish,
    "elu": nn.elu,
}


def default_init(scale: float = 1.0) -> nn.initializers.Initializer:
    """Glorot-uniform style init (as in FQL); ``scale`` shrinks output layers if wanted."""
    return nn.initializers.variance_scaling(scale, "fan_avg", "uniform")


def get_activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """Activation by name; raises ``ValueError`` listing the valid names."""
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; valid: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


class MLP(nn.Module):
    """Dense -> [LayerNorm] -> activation per hidden layer, then an optional linear output.

    LayerNorm sits before the activation (HIL-SERL / RLPD order): it keeps critic
    pre-activations bounded, which is what stabilises high update-to-data Q-learning.

    Input ``[..., in_dim]`` -> ``[..., out_dim]`` (or ``[..., hidden_dims[-1]]`` if no output).
    """

    hidden_dims: Sequence[int]
    out_dim: int | None = None
    activation: str = "gelu"
    layer_norm: bool = False
    # Compute dtype of the hidden layers (a name in COMPUTE_DTYPES). Parameters, LayerNorm and
    # the output layer stay float32, so "bfloat16" changes speed, not checkpoints or exports.
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = get_activation(self.activation)
        compute = COMPUTE_DTYPES[self.dtype]
        for width in self.hidden_dims:
            x = nn.Dense(width, kernel_init=default_init(), dtype=compute)(x)
            if self.layer_norm:
                x = nn.LayerNorm(dtype=jnp.float32)(x)
            x = act(x)
        if self.out_dim is not None:
            x = nn.Dense(self.out_dim, kernel_init=default_init(), dtype=jnp.float32)(x)
        return x.astype(jnp.float32)


def ensemblize(module_cls: type[nn.Module], num: int, in_axes: Any = None) -> type[nn.Module]:
    """Return a module class whose instances hold ``num`` independent copies of ``module_cls``.

    Parameters get a leading ``[num, ...]`` axis (``variable_axes={'params': 0}``) and each copy
    is initialised from its own RNG (``split_rngs={'params': True}``); inputs are broadcast
    (``in_axes=None``) unless told otherwise, outputs are stacked on axis 0.
    """
    return nn.vmap(
        module_cls,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=in_axes,
        out_axes=0,
        axis_size=num,
    )


# ----------------------------------------------------------------------------------------------
# Pixel encoder
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Observation encoder settings (only the pixel path has parameters)."""

    image_keys: tuple[str, ...] = ("wrist", "side")  # uint8 camera keys; any present => pixels
    proprio_key: str = "proprio"  # float vector fused with the image embeddings (x_t in R^18)
    state_key: str = "state"  # the low-dimensional observation read without cameras: "state",
    # or "privileged" for that ablation (the config sets it from env.obs_mode)
    stem_width: int = 64  # channels of the 7x7/2 stem convolution (ResNet convention)
    stage_widths: tuple[int, ...] = (64, 128, 256, 512)  # ResNet-10: one basic block per stage
    norm_groups: int = 4  # GroupNorm groups: no batch statistics, so updates stay pure functions
    spatial_features: int = 8  # learned spatial kernels per channel (HIL-SERL uses 8)
    bottleneck_dim: int = 256  # Dense + LayerNorm + tanh after the spatial embedding, per camera
    fusion_dims: tuple[int, ...] = (256,)  # MLP fusing camera embeddings with proprioception
    # Compute dtype of the ResNet backbone. "bfloat16" halves its memory traffic and uses the
    # GPU's bf16 tensor cores; parameters, norm statistics and everything after the backbone
    # stay float32 (mixed precision), so checkpoints and exports do not change.
    dtype: str = "float32"
    # One encoder for all of an agent's networks (QC-FQL on pixels), trained by the teacher's
    # flow loss and the critic's TD loss, its features read without gradient by the student
    # (DrQ-v2's scheme). False: each network owns its encoder, as in FQL and QC.
    shared: bool = False
    # A pretrained encoder file (`save_encoder`; experiments/pretrain_encoder.py) whose weights
    # replace the random ones of every encoder the agent has, before Stage I. "": from scratch.
    # Read by a fresh run only, so a saved run's config loads where the file is absent.
    init_from: str = ""
    # Keep the ResNet backbone as `init_from` gave it (HIL-SERL freezes its pretrained
    # ResNet-10): no gradient reaches it, so an update runs no backward pass through the
    # convolutions. The spatial kernels, bottlenecks and fusion MLP still learn.
    freeze_backbone: bool = False

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible field."""
        if not self.image_keys:
            raise ValueError("encoder.image_keys must name at least one camera")
        if self.stem_width <= 0 or self.stem_width % self.norm_groups:
            raise ValueError("encoder.stem_width must be positive and divisible by norm_groups")
        if len(self.stage_widths) == 0 or any(w <= 0 for w in self.stage_widths):
            raise ValueError("encoder.stage_widths must be a non-empty tuple of positive ints")
        if any(w % self.norm_groups for w in self.stage_widths):
            raise ValueError("encoder.stage_widths must all be divisible by norm_groups")
        if self.norm_groups <= 0:
            raise ValueError("encoder.norm_groups must be positive")
        if self.spatial_features <= 0:
            raise ValueError("encoder.spatial_features must be positive")
        if self.bottleneck_dim <= 0:
            raise ValueError("encoder.bottleneck_dim must be positive")
        if len(self.fusion_dims) == 0 or any(w <= 0 for w in self.fusion_dims):
            raise ValueError("encoder.fusion_dims must be a non-empty tuple of positive ints")
        if self.dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"encoder.dtype must be one of {sorted(COMPUTE_DTYPES)}, got {self.dtype!r}"
            )


class BasicBlock(nn.Module):
    """ResNet v1 basic block: two 3x3 convs with GroupNorm and an identity/projection skip."""

    width: int
    stride: int
    norm_groups: int
    dtype: Any = jnp.float32  # compute dtype; parameters stay float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        conv = functools.partial(nn.Conv, self.width, use_bias=False, dtype=self.dtype)
        norm = functools.partial(nn.GroupNorm, num_groups=self.norm_groups, dtype=self.dtype)
        residual = x
        y = conv((3, 3), (self.stride, self.stride))(x)
        y = nn.relu(norm()(y))
        y = conv((3, 3))(y)
        # Zero-init the last norm scale so every block starts as identity (Goyal et al.).
        y = norm(scale_init=nn.initializers.zeros)(y)
        if residual.shape != y.shape:
            residual = norm()(conv((1, 1), (self.stride, self.stride))(x))
        return nn.relu(y + residual)


class ResNet10(nn.Module):
    """ResNet-10 backbone: 7x7/2 stem, 3x3/2 max-pool, 4 stages of one basic block.

    ``uint8[N, H, W, 3]`` (or float in [0, 255]) -> ``float32[N, H/32, W/32, stage_widths[-1]]``,
    computed in ``dtype``.
    """

    stem_width: int = 64
    stage_widths: Sequence[int] = (64, 128, 256, 512)
    norm_groups: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        x = images.astype(jnp.float32) / 255.0 - 0.5  # centred; no ImageNet stats without weights
        x = nn.Conv(
            self.stem_width,
            (7, 7),
            (2, 2),
            padding=[(3, 3), (3, 3)],
            use_bias=False,
            dtype=self.dtype,
        )(x.astype(self.dtype))
        x = nn.relu(nn.GroupNorm(num_groups=self.norm_groups, dtype=self.dtype)(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")
        for i, width in enumerate(self.stage_widths):
            x = BasicBlock(width, 1 if i == 0 else 2, self.norm_groups, self.dtype)(x)
        return x.astype(jnp.float32)


class SpatialLearnedEmbeddings(nn.Module):
    """Per-channel learned spatial pooling (HIL-SERL): keeps *where* features are.

    ``[N, H, W, C]`` -> ``[N, C * num_features]`` with
    ``out[n, c, f] = sum_{h, w} x[n, h, w, c] * kernel[h, w, c, f]``.
    """

    num_features: int = 8

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        height, width, channels = features.shape[-3:]
        kernel = self.param(
            "kernel",
            nn.initializers.lecun_normal(),
            (height, width, channels, self.num_features),
        )
        out = jnp.einsum("nhwc,hwcf->ncf", features, kernel)
        return out.reshape(features.shape[0], channels * self.num_features)


class PixelEncoder(nn.Module):
    """Two cameras through one shared ResNet-10, per-camera spatial embedding + bottleneck,
    then fused with proprioception by a small LayerNorm MLP.

    The backbone is shared (both cameras batched through it at once); the spatial kernels and
    bottleneck are per camera because they encode view-specific *locations*.

    obs: ``{key: uint8[N, H, W, 3] for key in image_keys, proprio_key: float[N, P]}``
    -> ``float32[N, fusion_dims[-1]]``.
    """

    config: EncoderConfig

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        cfg = self.config
        keys = [k for k in cfg.image_keys if k in obs]
        images = jnp.concatenate([obs[k] for k in keys], axis=0)  # [K*N, H, W, 3]
        backbone = ResNet10(
            cfg.stem_width,
            cfg.stage_widths,
            cfg.norm_groups,
            COMPUTE_DTYPES[cfg.dtype],
            name="backbone",
        )
        maps = backbone(images)
        # frozen: zero gradients, so plain Adam (no weight decay) leaves the online weights
        # exactly as loaded; a target critic's copy follows them by Polyak averaging
        if cfg.freeze_backbone:
            maps = jax.lax.stop_gradient(maps)
        feature_maps = jnp.split(maps, len(keys), axis=0)
        embeddings = []
        for key, fmap in zip(keys, feature_maps, strict=True):
            emb = SpatialLearnedEmbeddings(cfg.spatial_features, name=f"spatial_{key}")(fmap)
            emb = nn.Dense(cfg.bottleneck_dim, kernel_init=default_init(), name=f"proj_{key}")(emb)
            embeddings.append(jnp.tanh(nn.LayerNorm(name=f"norm_{key}")(emb)))
        if cfg.proprio_key in obs:
            embeddings.append(obs[cfg.proprio_key].astype(jnp.float32))
        fused = jnp.concatenate(embeddings, axis=-1)
        return MLP(cfg.fusion_dims, activation="gelu", layer_norm=True, name="fusion")(fused)


# ----------------------------------------------------------------------------------------------
# Pretrained encoders: the ObsEncoder's parameters as one msgpack file, its description beside
# ----------------------------------------------------------------------------------------------


def save_encoder(
    path: str | Path, params: Any, meta: Mapping[str, Any], dtype: str = "float32"
) -> Path:
    """Write an :class:`ObsEncoder`'s parameters to ``path`` (msgpack) and ``meta`` (what it was
    trained on, its encoder config) to ``path`` + ``.json``. Returns ``path``.

    ``dtype="bfloat16"`` stores the weights in half the bytes (a file small enough to ship); a
    run casts them back to its own float32 parameters when it loads them (`with_encoder`)."""
    if dtype not in COMPUTE_DTYPES:
        raise ValueError(
            f"encoder file dtype must be one of {sorted(COMPUTE_DTYPES)}, got {dtype!r}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stored = jax.tree.map(lambda x: np.asarray(x, COMPUTE_DTYPES[dtype]), params)
    path.write_bytes(serialization.msgpack_serialize(stored))
    Path(f"{path}.json").write_text(json.dumps({**meta, "stored_dtype": dtype}, indent=1) + "\n")
    return path


def load_encoder(path: str | Path) -> Any:
    """The parameters `save_encoder` wrote; ``ValueError`` naming the file if it is unreadable."""
    try:
        params = serialization.msgpack_restore(Path(path).read_bytes())
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"encoder.init_from: {path} is not an encoder file ({e})") from e
    if not isinstance(params, dict) or "pixels" not in params:
        raise ValueError(f"encoder.init_from: {path} holds no pixel encoder")
    return params


def with_encoder(agent: Any, paths: Sequence[Sequence[str]], params: Any, source: str) -> Any:
    """``agent`` with the encoder subtree at each of ``paths`` (attribute, then dict keys)
    replaced by ``params``, broadcast over any leading (seed) axis and cast to the old dtype.
    ``ValueError`` naming ``source`` if the structure or a shape differs."""
    want = jax.tree.structure(params)

    def replace(tree: Any, keys: Sequence[str]) -> Any:
        if not keys:
            if jax.tree.structure(tree) != want:
                raise ValueError(f"encoder.init_from: {source} is another encoder architecture")

            def put(old: jax.Array, new: np.ndarray) -> jax.Array:
                own = tuple(old.shape[len(old.shape) - new.ndim :])  # without a seed axis
                if own != new.shape:
                    raise ValueError(
                        f"encoder.init_from: {source} has a leaf of shape {new.shape} where the "
                        f"agent's encoder has {own}"
                    )
                value = jnp.broadcast_to(jnp.asarray(new, old.dtype), old.shape)
                return jax.device_put(value, getattr(old, "sharding", None))

            return jax.tree.map(put, tree, params)
        return {**tree, keys[0]: replace(tree[keys[0]], keys[1:])}

    for attr, *keys in paths:
        agent = agent.replace(**{attr: replace(getattr(agent, attr), keys)})
    return agent


def has_images(obs: Mapping[str, Any], config: EncoderConfig) -> bool:
    """Whether ``obs`` is a pixel observation (decided from its keys, i.e. statically)."""
    return any(k in obs for k in config.image_keys)


class ObsEncoder(nn.Module):
    """The ``encode`` step: ``obs['state']`` as-is for state mode, the pixel encoder otherwise.

    ``obs`` dict -> ``float32[N, feature_dim]``.
    """

    config: EncoderConfig

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        if has_images(obs, self.config):
            return PixelEncoder(self.config, name="pixels")(obs)
        if self.config.state_key not in obs:
            raise KeyError(
                f"observation has neither camera keys {self.config.image_keys} nor "
                f"{self.config.state_key!r}; got {sorted(obs)}"
            )
        return obs[self.config.state_key].astype(jnp.float32)


# ----------------------------------------------------------------------------------------------
# Heads used by the agents. Each owns its encoder: actor and critic features are not shared,
# as in FQL/QC, so no loss leaks into another network through a common trunk (QC-FQL's
# `encoder.shared` instead feeds them one encoder's features, read as a state vector).
# ----------------------------------------------------------------------------------------------


class FlowField(nn.Module):
    """Flow-matching velocity ``v(s, x_t, t)``: obs, ``x [N, D]``, ``t [N, 1]`` -> ``[N, D]``."""

    action_dim: int
    hidden_dims: Sequence[int]
    activation: str = "gelu"
    layer_norm: bool = False
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)
    mlp_dtype: str = "float32"

    def setup(self) -> None:
        self.obs_encoder = ObsEncoder(self.encoder)
        self.mlp = MLP(
            self.hidden_dims, self.action_dim, self.activation, self.layer_norm, self.mlp_dtype
        )

    def encode(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        """Observation features, computed once per Euler integration rather than per step."""
        return self.obs_encoder(obs)

    def velocity(self, features: jax.Array, x: jax.Array, t: jax.Array) -> jax.Array:
        return self.mlp(jnp.concatenate([features, x, t], axis=-1))

    def __call__(self, obs: Mapping[str, jax.Array], x: jax.Array, t: jax.Array) -> jax.Array:
        return self.velocity(self.encode(obs), x, t)


class OneStepPolicy(nn.Module):
    """Distilled one-step student ``mu(s, z)``: obs, ``z [N, D]`` -> unclipped ``[N, D]``."""

    action_dim: int
    hidden_dims: Sequence[int]
    activation: str = "gelu"
    layer_norm: bool = False
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)
    mlp_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array], z: jax.Array) -> jax.Array:
        features = ObsEncoder(self.encoder, name="obs_encoder")(obs)
        mlp = MLP(
            self.hidden_dims, self.action_dim, self.activation, self.layer_norm, self.mlp_dtype
        )
        return mlp(jnp.concatenate([features, z], axis=-1))


class _QHead(nn.Module):
    hidden_dims: Sequence[int]
    activation: str
    layer_norm: bool
    mlp_dtype: str = "float32"

    @nn.compact
    def __call__(self, inputs: jax.Array) -> jax.Array:
        mlp = MLP(self.hidden_dims, 1, self.activation, self.layer_norm, self.mlp_dtype)
        return mlp(inputs)[..., 0]


class Critic(nn.Module):
    """Ensemble ``Q_i(s, a)``: obs, ``actions [N, D]`` -> ``[num_qs, N]``.

    One encoder feeds all ensemble heads (for pixels, an ensemble of ResNets would double the
    cost for little gain; HIL-SERL shares it too). Heads are independent via :func:`ensemblize`.
    ``encode`` / ``heads`` let a loss reuse one encoder pass for several action sets.
    """

    hidden_dims: Sequence[int]
    num_qs: int = 2
    activation: str = "gelu"
    layer_norm: bool = True
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)
    mlp_dtype: str = "float32"

    def setup(self) -> None:
        self.obs_encoder = ObsEncoder(self.encoder)
        self.ensemble = ensemblize(_QHead, self.num_qs)(
            self.hidden_dims, self.activation, self.layer_norm, self.mlp_dtype
        )

    def encode(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        return self.obs_encoder(obs)

    def heads(self, features: jax.Array, actions: jax.Array) -> jax.Array:
        return self.ensemble(jnp.concatenate([features, actions], axis=-1))

    def __call__(self, obs: Mapping[str, jax.Array], actions: jax.Array) -> jax.Array:
        return self.heads(self.encode(obs), actions)


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian head: obs -> ``(mean [N, D], log_std [N, D])`` before any squashing.

    ``log_std`` is soft-clamped into ``[log_std_min, log_std_max]`` with two softplus walls
    (PETS / MBPO): identity in the middle, so the initial std is about 1, and no hard clip
    whose gradient would die.
    """

    action_dim: int
    hidden_dims: Sequence[int]
    activation: str = "tanh"
    layer_norm: bool = True
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
        features = ObsEncoder(self.encoder, name="obs_encoder")(obs)
        hidden = MLP(self.hidden_dims, None, self.activation, self.layer_norm)(features)
        mean = nn.Dense(self.action_dim, kernel_init=default_init(), name="mean")(hidden)
        log_std = nn.Dense(self.action_dim, kernel_init=default_init(), name="log_std")(hidden)
        log_std = self.log_std_max - jax.nn.softplus(self.log_std_max - log_std)
        log_std = self.log_std_min + jax.nn.softplus(log_std - self.log_std_min)
        return mean, log_std


# ----------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------


def random_crop(key: jax.Array, images: jax.Array, pad: int) -> jax.Array:
    """DrQ / HIL-SERL shift augmentation: edge-pad by ``pad`` then crop back at a random offset.

    ``images [N, H, W, C]`` (any dtype, kept) -> same shape; one offset per image.
    """
    if pad == 0:
        return images
    n, height, width, channels = images.shape
    padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(key, (n, 2), 0, 2 * pad + 1)

    def crop(image: jax.Array, offset: jax.Array) -> jax.Array:
        return jax.lax.dynamic_slice(image, (offset[0], offset[1], 0), (height, width, channels))

    return jax.vmap(crop)(padded, offsets)


def augment_observations(
    key: jax.Array, obs: Mapping[str, jax.Array], image_keys: Sequence[str], pad: int
) -> dict[str, jax.Array]:
    """Random-crop every camera in ``obs`` independently; other entries pass through."""
    out = dict(obs)
    present = [k for k in image_keys if k in obs]
    for name, key_cam in zip(present, jax.random.split(key, max(len(present), 1)), strict=False):
        out[name] = random_crop(key_cam, obs[name], pad)
    return out


def augment_batch(
    key: jax.Array, batch: Mapping[str, Any], encoder: EncoderConfig, pad: int
) -> dict[str, Any]:
    """Random-crop the cameras of ``observations`` and ``next_observations`` (no-op for state)."""
    batch = dict(batch)
    if pad <= 0 or not has_images(batch["observations"], encoder):
        return batch
    key_obs, key_next = jax.random.split(key)
    batch["observations"] = augment_observations(
        key_obs, batch["observations"], encoder.image_keys, pad
    )
    if "next_observations" in batch:
        batch["next_observations"] = augment_observations(
            key_next, batch["next_observations"], encoder.image_keys, pad
        )
    return batch


# ----------------------------------------------------------------------------------------------
# Learner utilities shared by the agents
# ----------------------------------------------------------------------------------------------


def make_optimizer(
    learning_rate: float, grad_clip_norm: float | None
) -> optax.GradientTransformation:
    """Adam, optionally behind global-norm clipping (``None`` or ``<= 0`` disables clipping)."""
    adam = optax.adam(learning_rate)
    if grad_clip_norm is None or grad_clip_norm <= 0:
        return adam
    return optax.chain(optax.clip_by_global_norm(grad_clip_norm), adam)


def polyak(target: Any, online: Any, tau: float) -> Any:
    """``target <- (1 - tau) * target + tau * online`` leaf-wise."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def masked_mean(values: jax.Array, weights: jax.Array) -> jax.Array:
    """``sum(values * weights) / max(sum(weights), 1)``: a mean over the kept entries only."""
    weights = jnp.broadcast_to(weights, values.shape)
    return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def critic_weight(batch: Mapping[str, Any]) -> jax.Array:
    """Per-sample weight of the TD loss ``[N]``: the chunk stays in its episode up to its last
    step (``valid[:, -1]``) and its target is computable (``next_valid``)."""
    weight = batch["valid"][:, -1]
    if "next_valid" in batch:
        weight = weight * batch["next_valid"]
    return weight


def discounted_returns(batch: Mapping[str, Any], discount: float) -> jax.Array:
    """``sum_k discount^k r_{t+k} valid_k`` ``[N]``, recomputed with the *agent's* discount so a
    sampler built with another gamma can never silently disagree with ``discount ** h``."""
    rewards = batch["rewards"] * batch["valid"]
    powers = discount ** jnp.arange(rewards.shape[-1], dtype=rewards.dtype)
    return jnp.sum(rewards * powers, axis=-1)


def check_positive(name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def check_dims(name: str, dims: tuple[int, ...]) -> None:
    if not isinstance(dims, tuple) or not dims or any(int(d) <= 0 for d in dims):
        raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {dims!r}")
