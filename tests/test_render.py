"""The JAX ray caster: agreement with MuJoCo C's mj_ray, camera behaviour, jit hygiene, env obs."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv, render, scene
from iil_jax.envs.config import IMAGE_SHAPE, PROPRIO_DIM

GEOMGROUP = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # the renderer's default groups 0-2


@pytest.fixture(scope="module")
def world():
    """Compiled scene, a 128x128 renderer and one jitted, vmapped pose+render of two worlds.

    Every test renders pairs of worlds through this one function, so the file compiles the
    renderer once; `assert_max_traces` makes any retrace fail.
    """
    m, info = scene.build()
    mx = mjx.put_model(m)
    template = mjx.make_data(mx)
    r = render.Renderer.build(m, ("wrist", "side"), *IMAGE_SHAPE[:2])

    @jax.jit
    @chex.assert_max_traces(n=1)
    def frames(qpos):  # (2, nq) -> {camera: Frame with leading axis 2}
        def one(q):
            data = render.pose_data(mx, template, q)
            return {cam: render.render(r, data, cam) for cam in r.cameras}

        return jax.vmap(one)(qpos)

    def call(*qpos):
        out = frames(jnp.asarray(np.stack(qpos), jnp.float32))
        return [jax.tree.map(lambda a, i=i: a[i], out) for i in range(len(qpos))]

    return m, info, r, call


def _qpos(m, info, panel_offset=(0.0, 0.0, 0.0), panel_quat=None, arm_offset=None):
    """Arm at the staging configuration (plus `arm_offset`), panel at the staging pose + offset."""
    q = m.qpos0.copy()
    q[info.arm_qpos_adr] = info.q_staging + (0.0 if arm_offset is None else arm_offset)
    pa = info.panel_qpos_adr
    q[pa : pa + 3] = info.staging_pos + np.asarray(panel_offset)
    q[pa + 3 : pa + 7] = info.seat_quat if panel_quat is None else panel_quat
    return q


def _mj_data(m, qpos):
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    return d


def _camera_dirs(m, d, cam, rows, cols, height, width):
    """World view rays of pixels (rows, cols), written from MuJoCo's camera convention (-z forward,
    y up, vertical fovy, pixel centres, row 0 at the top), independently of the renderer's code."""
    c = m.cam(cam).id
    f = 0.5 * height / np.tan(np.deg2rad(m.cam_fovy[c]) / 2.0)  # focal length in pixels
    local = np.stack(
        [(cols + 0.5 - width / 2.0) / f, (height / 2.0 - rows - 0.5) / f, -np.ones(len(rows))], 1
    )
    local /= np.linalg.norm(local, axis=1, keepdims=True)
    return d.cam_xpos[c].copy(), local @ d.cam_xmat[c].reshape(3, 3).T


def _mj_ray(m, d, origin, dirs):
    gid = np.zeros(1, np.int32)
    dist, geom = [], []
    for v in dirs:
        dist.append(mujoco.mj_ray(m, d, origin, v, GEOMGROUP, 1, -1, gid))
        geom.append(gid[0])
    return np.array(dist), np.array(geom)


def test_nearest_hit_reduction_matches_numpy_with_ties():
    """render._min_hit against argmin: the nearest t per ray, ties to the lower geom id (argmin
    order, for ids given ascending), -1 where nothing is hit."""
    rng = np.random.default_rng(0)
    t = rng.choice(np.array([0.5, 1.0, 2.0, np.inf], np.float32), size=(9, 257))
    t[:, 0] = np.inf  # a ray that hits nothing
    t[[2, 5], 1] = 0.25  # a tie between two geoms
    ids = np.array([3, 4, 7, 8, 9, 11, 12, 15, 16], np.int32)
    t_min, g_min = jax.jit(render._min_hit)(
        jnp.asarray(t), jnp.broadcast_to(jnp.asarray(ids)[:, None], t.shape)
    )
    k = np.argmin(t, axis=0)
    expect = np.where(np.isfinite(t.min(0)), ids[k], -1)
    np.testing.assert_array_equal(np.asarray(t_min), t.min(0))
    np.testing.assert_array_equal(np.asarray(g_min), expect)
    assert int(g_min[1]) == 7 and int(g_min[0]) == -1


def test_depth_and_geom_id_match_mj_ray(world):
    """Sampled pixels of both cameras at two poses: same geom as mj_ray, distance within 0.05 mm."""
    m, info, r, frames = world
    rng = np.random.default_rng(0)
    # the second pose has arm and panel off nominal (panel off the cup: a harder picture)
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, np.array([0.9990482, 0.0, 0.0, 0.0436194]), info.seat_quat)
    arm = rng.uniform(-0.05, 0.05, 7)
    poses = [_qpos(m, info), _qpos(m, info, (0.004, -0.003, 0.002), quat, arm)]
    height, width = IMAGE_SHAPE[:2]
    seen = set()
    for qpos, out in zip(poses, frames(*poses), strict=True):
        d = _mj_data(m, qpos)
        for cam in r.cameras:
            rows, cols = rng.integers(0, height, 300), rng.integers(0, width, 300)
            origin, dirs = _camera_dirs(m, d, cam, rows, cols, height, width)
            ref_dist, ref_geom = _mj_ray(m, d, origin, dirs)
            geom = np.asarray(out[cam].geom_id)[rows, cols]
            dist = np.asarray(out[cam].dist)[rows, cols]
            same = geom == ref_geom
            # float32 vs float64 can only flip pixels whose ray grazes a silhouette edge
            assert same.mean() >= 0.99, f"{cam}: {np.flatnonzero(~same)}"
            np.testing.assert_allclose(dist[same], ref_dist[same], atol=5e-5)
            seen.update(ref_geom.tolist())
    assert len(seen - {-1}) >= 6  # the samples cover arm, cup, panel and buck, not one wall


def test_full_image_agrees_with_mj_ray_at_low_resolution(world):
    """Every pixel of a 24x32 (H x W, non-square) image, unbatched: the aspect ratio, the edges."""
    m, info, _, _ = world
    qpos = _qpos(m, info, (0.0, 0.002, 0.0))
    d = _mj_data(m, qpos)
    mx = mjx.put_model(m)
    template = mjx.make_data(mx)
    height, width = 24, 32
    r = render.Renderer.build(m, ("wrist", "side"), height, width)
    rows, cols = (a.ravel() for a in np.mgrid[:height, :width])

    @jax.jit
    def frames(q):
        data = render.pose_data(mx, template, q)
        return {cam: render.render(r, data, cam) for cam in r.cameras}

    outs = frames(jnp.asarray(qpos, jnp.float32))
    for cam, out in outs.items():
        origin, dirs = _camera_dirs(m, d, cam, rows, cols, height, width)
        ref_dist, ref_geom = _mj_ray(m, d, origin, dirs)
        geom, dist = np.asarray(out.geom_id).ravel(), np.asarray(out.dist).ravel()
        same = geom == ref_geom
        assert same.mean() >= 0.99
        np.testing.assert_allclose(dist[same], ref_dist[same], atol=5e-5)
        np.testing.assert_array_equal(ref_dist < 0, dist < 0)  # background where mj_ray misses


def test_colours_come_from_the_model(world):
    """Opaque geoms keep their rgba's hue under shading; the side view shows the buck's colour."""
    m, info, _, frames = world
    out = frames(_qpos(m, info), _qpos(m, info))[0]["side"]
    jamb = m.geom("buck_left").id
    pixels = np.asarray(out.rgb)[np.asarray(out.geom_id) == jamb].astype(float)
    assert len(pixels) > 100
    expected = m.geom_rgba[jamb, :3] / m.geom_rgba[jamb, 0]
    ratios = pixels / pixels[:, :1]
    np.testing.assert_allclose(ratios, np.broadcast_to(expected, ratios.shape), atol=0.02)
    assert out.rgb.dtype == jnp.uint8 and out.rgb.shape == IMAGE_SHAPE


def _project(m, d, cam, point, height, width):
    """Pinhole projection of a world point to (row, col) in continuous pixel units."""
    c = m.cam(cam).id
    p = d.cam_xmat[c].reshape(3, 3).T @ (point - d.cam_xpos[c])
    f = 0.5 * height / np.tan(np.deg2rad(m.cam_fovy[c]) / 2.0)
    return height / 2.0 - f * p[1] / -p[2], width / 2.0 + f * p[0] / -p[2]


def test_side_camera_resolves_the_gap_and_follows_the_panel(world):
    """Side view, centre row: the panel edge sits left of the jamb with the dark stop between;
    moving the panel 1 mm outwards (world -y) moves its edge right by the projected amount."""
    m, info, _, frames = world
    height, width = IMAGE_SHAPE[:2]
    row = height // 2
    poses = [_qpos(m, info, (0.0, dy, 0.0)) for dy in (0.0, -0.001)]
    edges = []
    for dy, qpos, out in zip((0.0, -0.001), poses, frames(*poses), strict=True):
        geom = np.asarray(out["side"].geom_id)[row]
        panel = np.flatnonzero(geom == info.panel_geom)
        jamb = np.flatnonzero(geom == info.buck_geoms[0])
        gap = geom[panel.max() + 1 : jamb.min()]
        assert gap.size >= 3 and np.all(gap == info.buck_geoms[4])  # the stop, through the gap
        # the silhouette is the panel's leading face's outer edge
        half = info.panel_half_size
        corner = info.staging_pos + np.array([half[2], -half[0] + dy, 0.0])
        predicted = _project(m, _mj_data(m, qpos), "side", corner, height, width)[1]
        edges.append((panel.max() + 1, predicted))
    (col0, pred0), (col1, pred1) = edges
    assert pred1 - pred0 > 2.0  # 1 mm is several pixels at this camera
    assert abs((col1 - col0) - (pred1 - pred0)) <= 1.0
    assert abs(col0 - pred0) <= 1.0


def test_side_camera_shows_the_seated_clearance(world):
    """Seated panel, centre row of the side view: the 1 mm gap between panel edge and jamb shows
    as a band of darker pixels (the slot: the panel's side face over the dark stop), ~2.6 px per
    mm of gap; it closes when the panel touches the jamb and widens when the gap doubles."""
    m, info, _, frames = world
    row = IMAGE_SHAPE[0] // 2

    def seated(dy):
        q = _qpos(m, info)
        pa = info.panel_qpos_adr
        q[pa : pa + 3] = info.seat_pos + np.array([0.0, dy, 0.0])
        return q

    def gap_pixels(frame):
        rgb = np.asarray(frame["side"].rgb, int)[row]
        geom = np.asarray(frame["side"].geom_id)[row]
        glass = rgb[IMAGE_SHAPE[1] // 4]  # well inside the panel's back face
        darker = np.abs(rgb - glass).max(axis=1) > 20
        return int(np.sum(darker & (geom != info.buck_geoms[0])))

    per_side = info.clearance / 2
    nominal, touching = frames(seated(0.0), seated(-per_side))
    doubled, _ = frames(seated(per_side), seated(0.0))
    assert 2 <= gap_pixels(nominal) <= 4
    assert gap_pixels(touching) == 0
    assert gap_pixels(doubled) >= gap_pixels(nominal) + 2


def test_wrist_camera_sees_the_panel_move_along_the_axis(world):
    """Panel pushed 5 mm along the insertion axis (off the cup): every wrist pixel that sees the
    panel's back face sees it 5 mm / cos(angle to the axis) farther."""
    m, info, _, frames = world
    axis = info.insertion_axis
    before, after = (f["wrist"] for f in frames(_qpos(m, info), _qpos(m, info, 0.005 * axis)))
    height, width = IMAGE_SHAPE[:2]
    rows, cols = (a.ravel() for a in np.mgrid[:height, :width])
    _, dirs = _camera_dirs(m, _mj_data(m, _qpos(m, info)), "wrist", rows, cols, height, width)
    cos = (dirs @ axis).reshape(height, width)
    panel = (np.asarray(before.geom_id) == info.panel_geom) & (
        np.asarray(after.geom_id) == info.panel_geom
    )
    assert panel.mean() > 0.5  # the panel fills most of the wrist view
    delta = np.asarray(after.dist - before.dist)[panel]
    np.testing.assert_allclose(delta, 0.005 / cos[panel], atol=5e-5)
    # (its colour rightly stays: a glass plane slid along its normal looks the same)


def _moved_arm(m, info, dy):
    """qpos with the suction face and panel moved by dy along world y (IK from staging)."""
    partial = {"arm_qpos_adr": info.arm_qpos_adr, "arm_dof_adr": info.arm_dof_adr}
    partial["tcp"] = info.tcp_site
    target = info.staging_pos - info.insertion_axis * info.grasp_offset + np.array([0, dy, 0])
    q_arm = scene._solve_ik(m, partial, target, info.seat_quat, info.q_staging)
    return _qpos(m, info, (0.0, dy, 0.0), arm_offset=q_arm - info.q_staging)


def test_wrist_camera_follows_the_arm(world):
    """Arm and panel moved 30 mm along world +y: through the glass, the left jamb's inner edge
    moves in the wrist image to where the pinhole projection of that edge says it goes."""
    m, info, _, frames = world
    height, width = IMAGE_SHAPE[:2]
    row = height // 2
    jamb = info.buck_geoms[0]
    poses = [_moved_arm(m, info, dy) for dy in (0.0, 0.03)]
    cols, predicted = [], []
    for qpos, out in zip(poses, frames(*poses), strict=True):
        seen = np.flatnonzero(np.asarray(out["wrist"].opaque_id)[row] == jamb)
        cols.append(seen.min())  # innermost jamb pixel: where its inner face meets the stop
        # that edge is the vertical line (back of the jamb, inner face); its column on this row
        # from the projection of two of its points
        d = _mj_data(m, qpos)
        x = d.geom_xpos[jamb][0] + m.geom_size[jamb][0]
        y = d.geom_xpos[jamb][1] + m.geom_size[jamb][1]
        (r1, c1), (r2, c2) = (
            _project(m, d, "wrist", np.array([x, y, z]), height, width) for z in (0.5, 0.7)
        )
        predicted.append(c1 + (c2 - c1) * (row + 0.5 - r1) / (r2 - r1))
    assert predicted[1] - predicted[0] > 3.0  # the camera moved with the arm
    for col, pred in zip(cols, predicted, strict=True):
        assert pred - 1.0 <= col <= pred + 1.0


def test_jits_once_vmaps_and_is_deterministic(world):
    """The shared vmapped program (one trace, enforced) is bit-identical on reruns and follows
    its inputs' order. (Unbatched rendering is checked against mj_ray at low resolution.)"""
    m, info, r, frames = world
    poses = [_qpos(m, info), _moved_arm(m, info, 0.01)]
    first, again, swapped = frames(*poses), frames(*poses), frames(*poses[::-1])
    for cam in r.cameras:
        a, b = np.asarray(first[0][cam].rgb), np.asarray(first[1][cam].rgb)
        assert a.shape == IMAGE_SHAPE and a.dtype == np.uint8
        np.testing.assert_array_equal(a, np.asarray(again[0][cam].rgb))
        np.testing.assert_array_equal(a, np.asarray(swapped[1][cam].rgb))
        assert not np.array_equal(a, b)


@pytest.fixture(scope="module")
def pixel_env():
    return BatchEnv(WindowInsertionEnv(EnvConfig(obs_mode="pixels", num_envs=2)))


def _check_obs(env, obs):
    spec = env.observation_spec()
    assert set(obs) == set(spec) == {"proprio", "wrist", "side"}
    for key, (shape, dtype) in spec.items():
        assert obs[key].shape == (2, *shape) and obs[key].dtype == dtype, key
    assert spec["proprio"][0] == (PROPRIO_DIM,)


def test_pixels_env_reset_and_step_shapes(pixel_env):
    """obs_mode='pixels' through BatchEnv (2 worlds): uint8 camera images next to proprio. The
    reset runs; the step is traced only (compiling it on CPU takes minutes: see the slow test)."""
    state = jax.jit(pixel_env.reset)(jax.random.key(0))
    _check_obs(pixel_env.env, state.obs)
    chex.assert_tree_all_finite(state.obs["proprio"])
    for cam in ("wrist", "side"):
        img = np.asarray(state.obs[cam])
        assert img.std() > 5  # a picture, not a blank
        assert not np.array_equal(img[0], img[1])  # random starts differ
    action = jnp.zeros((2, 7)).at[:, 6].set(1.0)
    nxt = jax.eval_shape(pixel_env.step, state, action)
    _check_obs(pixel_env.env, nxt.obs)
    _check_obs(pixel_env.env, nxt.info["terminal_obs"])


@pytest.mark.slow
def test_pixels_env_step_sees_the_push(pixel_env):
    """A jitted pixel-mode step: pushing along the insertion axis changes the side view."""
    state = jax.jit(pixel_env.reset)(jax.random.key(0))
    nxt = jax.jit(pixel_env.step)(state, jnp.zeros((2, 7)).at[:, 0].set(1.0).at[:, 6].set(1.0))
    _check_obs(pixel_env.env, nxt.obs)
    assert np.abs(np.asarray(nxt.obs["side"], int) - np.asarray(state.obs["side"], int)).max() > 50


# ----------------------------------------------------------------------------- culling
def test_fast_sets_leave_out_the_arm_links_no_camera_sees(pixel_env):
    r = pixel_env.env.renderer
    side, wrist = (set(r.culled[r.cameras.index(c)]) for c in ("side", "wrist"))
    links = {g for g in range(r.geom_type.size) if 1 <= g <= 5}  # link0-link4, the arm's base
    assert links <= side and links <= wrist
    window = pixel_env.env.info.panel_geom
    buck = set(pixel_env.env.info.buck_geoms)
    for k in range(len(r.cameras)):  # each camera keeps the panel and (some of) the buck
        kept = {int(g) for c in r.fast_classes[k] for g in c.ids}
        assert window in kept and kept & buck and 0 in kept  # 0: the floor, never culled


@pytest.fixture(scope="module")
def culled_pair(pixel_env):
    """Jitted (batched poses -> (images, full)) for the env's culled renderer and for one
    without culling, and the start poses of two worlds."""
    env = pixel_env.env
    plain = render.Renderer.build(env.mj_model, ("wrist", "side"), *IMAGE_SHAPE[:2])

    @jax.jit
    @chex.assert_max_traces(n=1)
    def culled(d):
        return render.render_batch(env.renderer, d)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def full(d):
        return render.render_batch(plain, d)

    state = jax.jit(pixel_env.reset)(jax.random.key(3))
    poses = jax.jit(jax.vmap(lambda q: render.pose_data(env.smooth_model, env._template, q)))(
        state.data.qpos
    )
    return culled, full, poses, env.renderer


def test_culling_gives_the_full_images_at_the_starts(culled_pair):
    culled, plain, poses, _ = culled_pair
    (fast, full_used), (ref, _) = culled(poses), plain(poses)
    assert not bool(full_used)  # the starts lie inside the fast sets' envelope
    for cam in ("wrist", "side"):
        np.testing.assert_array_equal(np.asarray(fast[cam]), np.asarray(ref[cam]))


def _into_side_view(poses, r, geom, world, depth, offset):
    """`poses` with `geom` of `world` moved to `depth` m along the side camera's view axis,
    `offset` m off it (right, up), as though the arm had swung there."""
    cam = int(r.cam_ids[r.cameras.index("side")])
    mat, pos = poses.cam_xmat[world, cam], poses.cam_xpos[world, cam]
    point = pos - depth * mat[:, 2] + offset[0] * mat[:, 0] + offset[1] * mat[:, 1]
    return poses.replace(geom_xpos=poses.geom_xpos.at[world, geom].set(point))


def test_a_culled_geom_in_view_falls_back_to_the_full_scene(culled_pair):
    """Exactness of the fallback, and that the test behind it is conservative: wherever a
    culled geom shows in the full render, the batch takes the full path."""
    culled, plain, poses, r = culled_pair
    side = r.cameras.index("side")
    geom = int(r.culled[side][-1])
    # placements on the view axis short of the buck (0.14 m away) and across the view's edge
    # (the side camera sees +-10 deg: +-0.018 m at 0.1 m)
    rng = np.random.default_rng(0)
    for depth, off in [(0.07, (0.0, 0.0))] + [
        (float(rng.uniform(0.03, 0.2)), tuple(rng.uniform(-0.08, 0.08, 2))) for _ in range(5)
    ]:
        moved = _into_side_view(poses, r, geom, 1, depth, off)
        (images, full_used), (ref, _) = culled(moved), plain(moved)
        for cam in ("wrist", "side"):
            np.testing.assert_array_equal(np.asarray(images[cam]), np.asarray(ref[cam]))
        one = jax.tree.map(lambda a: a[1], moved)
        seen = np.asarray(render.render(r, one, "side").geom_id == geom).any()
        assert bool(full_used) or not seen, (depth, off)
        if depth == 0.07:  # on the axis: seen, and the fast set alone would have missed it
            assert seen and bool(full_used)
            fast_only = np.asarray(render.render(r, one, "side", fast=True).rgb)
            assert not np.array_equal(fast_only, np.asarray(ref["side"][1]))


@pytest.mark.slow  # ~2 min on 2 CPU cores (compiles the vmapped pixel env)
def test_vmapped_batch_env_renders_once_per_batch_like_map(pixel_env):
    """BatchEnv under vmap renders the whole batch after the worlds reset (no per-world images)
    and gets the same observation as the per-world path (lax.map); the step's structure is the
    same too (traced: compiling it takes minutes on CPU)."""
    cfg = pixel_env.env.cfg
    vmapped = BatchEnv(WindowInsertionEnv(dataclasses.replace(cfg, batch_mode="vmap")))
    assert vmapped._batch_images and not pixel_env._batch_images
    key = jax.random.key(5)
    a, b = jax.jit(vmapped.reset)(key), jax.jit(pixel_env.reset)(key)
    own, _ = jax.jit(jax.vmap(vmapped.env.render_world))(a.data.qpos)
    # vmapped and mapped IK differ in the last float bits, so the poses do too
    np.testing.assert_allclose(a.obs["proprio"], b.obs["proprio"], atol=1e-5)
    for cam in ("wrist", "side"):
        np.testing.assert_array_equal(np.asarray(a.obs[cam]), np.asarray(own[cam]))
        np.testing.assert_array_equal(np.asarray(a.info["terminal_obs"][cam]), a.obs[cam])
        assert np.mean(np.asarray(a.obs[cam]) != np.asarray(b.obs[cam])) < 1e-3
    assert np.asarray(a.metrics["env/render_full"]).tolist() == [0.0, 0.0]
    action = jnp.zeros((2, 7)).at[:, 6].set(1.0)
    nxt = jax.eval_shape(vmapped.step, a, action)
    assert jax.tree.structure(nxt) == jax.tree.structure(jax.eval_shape(pixel_env.step, b, action))
    _check_obs(vmapped.env, nxt.obs)
    _check_obs(vmapped.env, nxt.info["terminal_obs"])


@pytest.mark.slow  # ~1 min on 2 CPU cores
def test_terminal_frames_use_spare_slots_then_a_full_pass():
    """The finished worlds' last frames: none finished, up to `spare_renders` (spare slots), or
    more (a pass over the batch) all give the stepped qpos's images where done (a batch of
    another size rounds a few colours differently: +-1 of 255)."""
    env = WindowInsertionEnv(EnvConfig(obs_mode="pixels", num_envs=4, batch_mode="vmap"))
    benv = BatchEnv(env)
    assert benv.spare_renders == 1
    qpos = jax.jit(benv.reset)(jax.random.key(0)).data.qpos  # 4 different starts
    want, _ = jax.jit(env.render_batch)(qpos)
    blank = {c: jnp.zeros_like(want[c]) for c in want}
    frames = jax.jit(chex.assert_max_traces(n=1)(benv._terminal_frames))
    for done in ([0, 0, 0, 0], [0, 0, 1, 0], [1, 1, 0, 1]):
        got = frames(qpos, jnp.asarray(done, bool), blank)
        for cam in want:
            for w, d in enumerate(done):
                g = np.asarray(got[cam][w], int)
                if not d:
                    assert not g.any()
                    continue
                expect = np.asarray(want[cam][w], int)
                assert np.abs(g - expect).max() <= 1 and np.mean(g != expect) < 1e-3


@pytest.mark.slow
def test_vmapped_pixel_step_matches_the_per_world_step(pixel_env):
    """A jitted vmapped pixel step (one batch render, terminal frames in spare slots) against
    the lax.map step, with one of the two worlds at its last step so that it resets."""
    cfg = pixel_env.env.cfg
    vmapped = BatchEnv(WindowInsertionEnv(dataclasses.replace(cfg, batch_mode="vmap")))
    state = jax.jit(pixel_env.reset)(jax.random.key(2))
    step_count = state.info["step"].at[1].set(cfg.horizon - 1)  # world 1 times out now
    state = state.replace(info={**state.info, "step": step_count})
    action = jnp.zeros((2, 7)).at[:, 0].set(0.5).at[:, 6].set(1.0)
    a, b = jax.jit(vmapped.step)(state, action), jax.jit(pixel_env.step)(state, action)
    assert np.asarray(a.done).tolist() == np.asarray(b.done).tolist() == [0.0, 1.0]
    for tree in ("obs", "terminal"):
        x = a.obs if tree == "obs" else a.info["terminal_obs"]
        y = b.obs if tree == "obs" else b.info["terminal_obs"]
        np.testing.assert_allclose(x["proprio"], y["proprio"], atol=1e-4)
        for cam in ("wrist", "side"):
            diff = np.abs(np.asarray(x[cam], int) - np.asarray(y[cam], int))
            assert np.mean(diff > 1) < 1e-3, (tree, cam)
    # world 1's last frame is not its reset frame
    assert not np.array_equal(a.obs["side"][1], a.info["terminal_obs"]["side"][1])
