"""Networks: MLP options, nn.vmap ensembles, the ResNet-10 pixel encoder and augmentation."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.agents import networks as nets

TINY_ENCODER = nets.EncoderConfig(
    stem_width=4, stage_widths=(4, 8, 8, 8), norm_groups=2, spatial_features=2,
    bottleneck_dim=8, fusion_dims=(16,),
)  # fmt: skip


def pixel_obs(key, n=2, size=32):
    key_wrist, key_side, key_proprio = jax.random.split(key, 3)
    return {
        "wrist": jax.random.randint(key_wrist, (n, size, size, 3), 0, 256).astype(jnp.uint8),
        "side": jax.random.randint(key_side, (n, size, size, 3), 0, 256).astype(jnp.uint8),
        "proprio": jax.random.normal(key_proprio, (n, 18)),
    }


def test_mlp_layer_norm_and_activation():
    x = jnp.ones((3, 5))
    plain = nets.MLP((8, 8), out_dim=2, activation="relu")
    normed = nets.MLP((8, 8), out_dim=2, activation="tanh", layer_norm=True)
    p_plain = plain.init(jax.random.key(0), x)["params"]
    p_normed = normed.init(jax.random.key(0), x)["params"]
    assert not any("LayerNorm" in k for k in p_plain)
    assert sum("LayerNorm" in k for k in p_normed) == 2
    assert plain.apply({"params": p_plain}, x).shape == (3, 2)
    # Without an output layer the last hidden activation comes back (tanh => bounded).
    hidden = nets.MLP((8,), activation="tanh")
    out = hidden.apply(hidden.init(jax.random.key(1), x), x * 100)
    assert out.shape == (3, 8) and float(jnp.max(jnp.abs(out))) <= 1.0
    with pytest.raises(ValueError, match="activation"):
        nets.get_activation("sigmoidish")


def test_ensemble_members_are_independent():
    critic = nets.Critic((16, 16), num_qs=3)
    obs, act = {"state": jnp.ones((4, 6))}, jnp.zeros((4, 2))
    params = critic.init(jax.random.key(0), obs, act)["params"]
    kernel = params["ensemble"]["MLP_0"]["Dense_0"]["kernel"]
    assert kernel.shape == (3, 8, 16)  # leading ensemble axis
    assert not np.allclose(kernel[0], kernel[1])  # split_rngs: different inits
    q = critic.apply({"params": params}, obs, act)
    assert q.shape == (3, 4)
    assert not np.allclose(q[0], q[1])


def test_spatial_learned_embeddings_match_loop():
    layer = nets.SpatialLearnedEmbeddings(num_features=3)
    x = jax.random.normal(jax.random.key(0), (2, 4, 5, 6))
    params = layer.init(jax.random.key(1), x)["params"]
    out = np.asarray(layer.apply({"params": params}, x))
    kernel, xs = np.asarray(params["kernel"]), np.asarray(x)
    expected = np.zeros((2, 6, 3))
    for n in range(2):
        for c in range(6):
            for f in range(3):
                expected[n, c, f] = np.sum(xs[n, :, :, c] * kernel[:, :, c, f])
    np.testing.assert_allclose(out, expected.reshape(2, 18), rtol=1e-4, atol=1e-5)


def test_pixel_encoder_shares_backbone_across_cameras():
    encoder = nets.ObsEncoder(TINY_ENCODER)
    obs = pixel_obs(jax.random.key(0), n=2, size=128)
    params = jax.jit(encoder.init)(jax.random.key(1), obs)["params"]["pixels"]
    apply = jax.jit(encoder.apply)
    assert set(params) == {
        "backbone", "spatial_wrist", "spatial_side", "proj_wrist", "proj_side",
        "norm_wrist", "norm_side", "fusion",
    }  # fmt: skip
    # 128 -> stem /2 -> pool /2 -> 3 strided stages /8 = 4x4 feature maps.
    assert params["spatial_wrist"]["kernel"].shape == (4, 4, 8, 2)
    features = apply({"params": {"pixels": params}}, obs)
    assert features.shape == (2, 16) and bool(jnp.all(jnp.isfinite(features)))
    # Swapping the two images changes the features: the cameras are not interchangeable.
    swapped = {**obs, "wrist": obs["side"], "side": obs["wrist"]}
    assert not np.allclose(features, apply({"params": {"pixels": params}}, swapped))


@pytest.mark.slow  # ~40 s on 2 CPU cores (bf16 convolutions are slow there)
def test_bfloat16_backbone_keeps_float32_params_and_tracks_float32():
    """Mixed precision: the same float32 parameters, computed in bf16, give nearly the same
    features (bf16 keeps 8 mantissa bits) and float32 gradients."""
    obs = pixel_obs(jax.random.key(0), n=4, size=64)
    f32 = nets.ObsEncoder(TINY_ENCODER)
    bf16 = nets.ObsEncoder(dataclasses.replace(TINY_ENCODER, dtype="bfloat16"))
    variables = f32.init(jax.random.key(1), obs)
    assert jax.tree.structure(variables) == jax.tree.structure(bf16.init(jax.random.key(1), obs))
    out32, out16 = f32.apply(variables, obs), bf16.apply(variables, obs)
    assert out16.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(out16)))
    np.testing.assert_allclose(out16, out32, atol=0.05)
    assert not np.array_equal(out16, out32)  # the backbone did run in bf16
    grads = jax.grad(lambda v: jnp.sum(bf16.apply(v, obs) ** 2))(variables)
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads))
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))


def test_bfloat16_mlp_keeps_float32_params_and_tracks_float32():
    """bf16 hidden layers over the same float32 parameters: nearly the same output, in float32,
    and float32 gradients (LayerNorm and the output layer compute in float32)."""
    x = jax.random.normal(jax.random.key(0), (16, 12))
    f32 = nets.MLP((64, 64), 5, layer_norm=True)
    bf16 = nets.MLP((64, 64), 5, layer_norm=True, dtype="bfloat16")
    variables = f32.init(jax.random.key(1), x)
    assert jax.tree.structure(variables) == jax.tree.structure(bf16.init(jax.random.key(1), x))
    out32, out16 = f32.apply(variables, x), bf16.apply(variables, x)
    assert out16.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(out16)))
    np.testing.assert_allclose(out16, out32, atol=0.05 * float(jnp.max(jnp.abs(out32))))
    assert not np.array_equal(out16, out32)  # the hidden layers did run in bf16
    grads = jax.grad(lambda v: jnp.sum(bf16.apply(v, x) ** 2))(variables)
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads))


def test_state_encoder_passes_state_through():
    encoder = nets.ObsEncoder(nets.EncoderConfig())
    obs = {"state": jnp.arange(6.0).reshape(2, 3)}
    variables = encoder.init(jax.random.key(0), obs)
    assert jax.tree.leaves(variables) == []
    np.testing.assert_array_equal(encoder.apply(variables, obs), obs["state"])
    with pytest.raises(KeyError, match="state"):
        encoder.init(jax.random.key(0), {"proprio": jnp.zeros((2, 3))})


def test_encoder_config_validation_names_field():
    with pytest.raises(ValueError, match="stage_widths"):
        nets.EncoderConfig(stage_widths=(4, 6), norm_groups=4).validate()
    with pytest.raises(ValueError, match="spatial_features"):
        nets.EncoderConfig(spatial_features=0).validate()
    with pytest.raises(ValueError, match=r"encoder\.dtype"):
        nets.EncoderConfig(dtype="float16").validate()
    nets.EncoderConfig().validate()
    TINY_ENCODER.validate()


def test_random_crop_is_a_shift_and_keeps_dtype():
    images = pixel_obs(jax.random.key(0), n=8, size=16)["wrist"]
    cropped = jax.jit(nets.random_crop, static_argnums=2)(jax.random.key(1), images, 4)
    assert cropped.dtype == jnp.uint8 and cropped.shape == images.shape
    assert nets.random_crop(jax.random.key(1), images, pad=0) is images
    padded = np.pad(np.asarray(images), ((0, 0), (4, 4), (4, 4), (0, 0)), mode="edge")
    shifted = 0
    for n in range(8):
        windows = [
            (dy, dx)
            for dy in range(9)
            for dx in range(9)
            if np.array_equal(padded[n, dy : dy + 16, dx : dx + 16], cropped[n])
        ]
        assert windows, "crop must be a window of the padded image"
        shifted += windows[0] != (4, 4)
    assert shifted > 0
    obs = pixel_obs(jax.random.key(2), n=3, size=16)
    out = nets.augment_observations(jax.random.key(3), obs, ("wrist", "side"), 4)
    np.testing.assert_array_equal(out["proprio"], obs["proprio"])


def test_augment_batch_crops_both_observations_and_skips_state():
    obs = pixel_obs(jax.random.key(0), n=4, size=16)
    batch = {"observations": obs, "next_observations": obs}
    out = jax.jit(lambda k, b: nets.augment_batch(k, b, TINY_ENCODER, 4))(jax.random.key(1), batch)
    for name in ("observations", "next_observations"):
        assert out[name]["wrist"].dtype == jnp.uint8
        np.testing.assert_array_equal(out[name]["proprio"], obs["proprio"])
    # Independent crops: the next observation is not shifted like the current one.
    assert not np.array_equal(out["observations"]["wrist"], out["next_observations"]["wrist"])
    state = {"observations": {"state": jnp.ones((2, 3))}}
    assert nets.augment_batch(jax.random.key(2), state, TINY_ENCODER, 4) == state
